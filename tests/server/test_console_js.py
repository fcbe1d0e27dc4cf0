"""The page's safety and statistics logic (web/js/safety.js, stats.js, video.js header parsing), run in
Node when it is installed (no npm packages needed)."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import time

import pytest

from pipeline.types import FrameResult, InstrumentDistance, RegistrationState, Status
from server.build_web import WEB_DIR
from server.console.feed import FramePacket
from server.console.wire import pack_frame

NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(NODE is None, reason="node is not installed")


def run_module(body: str) -> object:
    js = WEB_DIR / "js"
    script = (
        f'const safety = await import("{(js / "safety.js").as_uri()}");\n'
        f'const stats = await import("{(js / "stats.js").as_uri()}");\n'
        f'globalThis.WebSocket = class {{}};\n'
        f'const video = await import("{(js / "video.js").as_uri()}");\n'
        f'const paint = await import("{(js / "paint.js").as_uri()}");\n'
        f"const out = await (async () => {{ {body} }})();\n"
        "console.log(JSON.stringify(out));\n"
    )
    proc = subprocess.run([NODE, "--input-type=module", "-e", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_frame_age_uses_server_time_on_server_and_local_time_after():
    out = run_module("return [safety.frameAgeMs(1000, 1030, 5000, 5100), safety.frameAgeMs(NaN, 1, 1, 1)];")
    assert out == [130, None]  # Infinity serialises as null


def test_gauge_reading_rules():
    out = run_module("""
      const f = {capture_ms: 1000, send_ms: 1010, psm1: {distance_mm: 23.4}, psm2: {distance_mm: null}};
      const opts = (now, connected = true) => ({staleMs: 200, connected, nowMs: now});
      return {
        fresh: safety.gaugeReading(f, 5000, "psm1", opts(5100)),
        edge: safety.gaugeReading(f, 5000, "psm1", opts(5190)),
        stale: safety.gaugeReading(f, 5000, "psm1", opts(5191)),
        unknown: safety.gaugeReading(f, 5000, "psm2", opts(5100)),
        disconnected: safety.gaugeReading(f, 5000, "psm1", opts(5100, false)),
        none: safety.gaugeReading(null, null, "psm1", opts(5100)),
      };
    """)
    assert out["fresh"] == {"mm": 23.4, "reason": None}
    assert out["edge"]["mm"] == 23.4  # 10 ms on the server + 190 ms here = 200 ms: still fresh
    assert out["stale"]["mm"] is None and out["stale"]["reason"].startswith("stale (201 ms)")
    assert out["unknown"] == {"mm": None, "reason": "unknown"}
    assert out["disconnected"]["mm"] is None and out["none"]["mm"] is None


def test_a_stale_registration_is_no_data_with_its_reason():
    """The server nulls the distances of a frame presented with a registration older than stale_after_s
    (``REGISTRATION_STALE``); the gauge says why, with the age the telemetry carries."""
    out = run_module("""
      const f = {capture_ms: 1000, send_ms: 1010, status: ["REGISTRATION_STALE"], perception: {seq: 3, age_ms: 266.7},
                 psm1: {distance_mm: null}, psm2: {distance_mm: null}};
      const none = {...f, perception: {seq: null, age_ms: null}};
      const opts = {staleMs: 200, connected: true, nowMs: 5010};
      return [safety.gaugeReading(f, 5000, "psm1", opts), safety.gaugeReading(none, 5000, "psm2", opts)];
    """)
    assert out == [{"mm": None, "reason": "registration stale (267 ms)"},
                   {"mm": None, "reason": "registration stale (none ms)"}]


def test_latency_percentiles_and_rate():
    out = run_module("""
      const l = new stats.LatencyStats(1000);
      for (let i = 1; i <= 100; i++) l.add(i);
      l.add(NaN);
      const r = new stats.RateMeter(2000);
      for (let t = 0; t <= 1000; t += 50) r.tick(t);
      return {s: l.summary(), rate: r.rate(1000)};
    """)
    assert out["s"] == {"n": 100, "window": 100, "last": 100, "p50": 50, "p95": 95, "max": 100}
    assert out["rate"] == pytest.approx(20.0)


def test_header_parsed_as_the_server_packs_it():
    r = FrameResult(seq=77, stamp_s=0.0, processed_wall_s=time.time(), status=Status.OK,
                    psm1=InstrumentDistance(), psm2=InstrumentDistance(), registration=RegistrationState(), stage_ms={})
    pkt = FramePacket(123456, r, capture_wall_s=1_700_000_000.125, read_wall_s=0, jpeg_quality=80)
    msg = pack_frame("plain_right", pkt, b"\xff\xd8jpeg", send_wall_s=1_700_000_000.25)
    b64 = base64.b64encode(msg).decode()
    out = run_module(f"""
      const bytes = Uint8Array.from(atob("{b64}"), (c) => c.charCodeAt(0));
      const h = video.parseHeader(bytes.buffer);
      let bad = null;
      try {{ video.parseHeader(new Uint8Array(40).buffer); }} catch (e) {{ bad = e.message; }}
      return {{h, bad, jpeg: Array.from(bytes.slice(video.HEADER_BYTES, video.HEADER_BYTES + 2))}};
    """)
    h = out["h"]
    assert h["stream"] == "plain_right" and h["plain"] is True and h["seq"] == 123456 and h["sourceSeq"] == 77
    assert h["captureMs"] == pytest.approx(1_700_000_000_125.0) and h["sendMs"] == pytest.approx(1_700_000_000_250.0)
    assert out["bad"] == "bad magic" and out["jpeg"] == [0xFF, 0xD8]


def test_paint_sync_runs_updates_with_the_video_and_urgent_changes_at_once():
    # 15 fps video for 1 s, then 300 ms without video; a task with every frame, one at 4 Hz, and an urgent
    # condition that flips once while the video runs.
    out = run_module("""
      const p = new paint.PaintSync({ idleMs: 100, tickMs: 50 });
      const log = { safety: [], panels: [] };
      let flip = false;
      p.add(() => log.safety.push(now), 0, () => { const f = flip; flip = false; return f; });
      p.add(() => log.panels.push(now), 250);
      let now = 0;
      const timeline = [];
      for (let t = 0; t <= 1300; t += 1) timeline.push(t);
      let nextFrame = 0;
      const frames = [];
      for (now of timeline) {
        if (now === 510) flip = true;   // e.g. a gauge went to NO DATA between two frames
        if (now < 1000 && now >= nextFrame) { p.videoFrame(now); frames.push(now); nextFrame += 1000 / 15; }
        if (now % 50 === 0) p.tick(now);
      }
      return { log, runs: p.runs, frames };
    """)
    safety, panels = out["log"]["safety"], out["log"]["panels"]
    frames = out["frames"]
    assert len(frames) == 15
    with_video = [t for t in safety if t < 1000]
    assert 550 in with_video  # the urgent change: at the next tick after it (510 -> 550), not the next frame
    assert sorted(set(with_video) - {550}) == [t for t in frames if t < 1000]  # otherwise once per frame
    idle = [t for t in safety if t >= 1000]
    last = frames[-1]  # ~933 ms
    assert idle == [t for t in range(1000, 1301, 50) if t - last > 100] == [1050, 1100, 1150, 1200, 1250, 1300]
    assert [t for t in panels if t < 1000] == frames[::4]  # every 4th frame at 15 fps
    assert [t for t in panels if t >= 1000] == [1050, 1300]  # then on its own 250 ms period (last: 800)
    assert out["runs"] == {"video": 15 + 4, "timer": 6 + 2, "urgent": 1}


def test_gauge_dom_writes_dial_over_the_image_and_bar():
    """gauges.js against a minimal fake DOM that counts writes. A dial over the image's own dial
    (``imageShowsValue``) touches the DOM only when it changes between the image's value and NO DATA, never
    per value; a bar gauge scales its fill (transform, no layout) and keeps its text."""
    gauges = (WEB_DIR / "js" / "gauges.js").as_uri()
    out = run_module(f"""
        let writes = 0;
        const el = () => {{
          const e = {{ _t: "", _s: {{}}, _a: {{}}, title: "",
            classList: {{ set: new Set(), toggle(c, on) {{ const had = this.set.has(c); if (on === undefined) on = !had;
              if (on !== had) {{ writes += 1; on ? this.set.add(c) : this.set.delete(c); }} }}, add(c) {{ this.toggle(c, true); }},
              contains(c) {{ return this.set.has(c); }} }},
            setAttribute(k, v) {{ writes += 1; this._a[k] = v; }},
            querySelector: () => e, }};
          e.dataset = new Proxy({{}}, {{ set(o, k, v) {{ writes += 1; o[k] = v; return true; }} }});
          e.style = new Proxy({{}}, {{ set(o, k, v) {{ writes += 1; o[k] = v; return true; }} }});
          Object.defineProperty(e, "textContent", {{ get() {{ return this._t; }}, set(v) {{ writes += 1; this._t = v; }} }});
          Object.defineProperty(e, "innerHTML", {{ set(v) {{}} }});
          return e;
        }};
        const {{ Gauge }} = await import("{gauges}");
        const root = el();
        const dial = new Gauge(root, {{ label: "L", variant: "dial", imageShowsValue: true }});
        const w0 = writes;
        dial.show(12.3); const afterFirst = writes - w0; const state1 = root.dataset.state;
        dial.show(12.4); dial.show(40.0); dial.show(3.0); const perValue = writes - w0 - afterFirst;
        dial.show(null, "stale (250 ms)");
        const noData = [root.dataset.state, root.classList.contains("nodata"), root.classList.contains("from-image"), root._t];
        dial.show(20.0);
        const back = [root.dataset.state, root.classList.contains("from-image"), dial.value];
        const bar = new Gauge(el(), {{ label: "B", scaleMm: 60 }});
        bar.show(15.0);
        return {{ afterFirst, state1, perValue, noData, back, fill: bar.fillEl.style.transform, text: bar.valueEl._t }};
    """)
    assert out["state1"] == "image" and out["afterFirst"] > 0
    assert out["perValue"] == 0  # no DOM write per value while the image shows it
    assert out["noData"] == ["nodata", True, False, "NO DATA"]
    assert out["back"] == ["image", True, 20.0]
    assert out["fill"] == "scaleX(0.250)" and out["text"] == "1.5 cm"


def test_latency_budget_joins_server_and_page_legs_by_seq():
    """budget.js: a frame's server legs (telemetry ``timing_ms``) and the page's (received, decoded, drawn) are
    joined by ``seq`` whichever arrives first; an unpaired frame adds nothing; p95 over budget is visible."""
    js = (WEB_DIR / "js" / "budget.js").as_uri()
    out = run_module(f"""
        const {{ LatencyBudget, BUDGET_MS, LEGS }} = await import("{js}");
        const b = new LatencyBudget();
        const server = (seq, pub) => ({{ source: 1, queue: 2, perceive: 30, finish: 20, encode: 5, server: 58,
                                         published_ms: pub }});
        b.serverFrame(1, server(1, 10058));                       // telemetry first
        b.pageFrame(1, {{ recvLocal: 10060, decodedLocal: 10066, drawLocal: 10080, captureMs: 10000 }});
        b.pageFrame(2, {{ recvLocal: 10100, decodedLocal: 10104, drawLocal: 10110, captureMs: 10033 }});  // video first
        b.serverFrame(2, server(2, 10091));
        b.serverFrame(3, server(3, 10124));                       // never drawn
        const s = b.summary();
        const sum = LEGS.reduce((a, k) => a + BUDGET_MS[k], 0);
        return {{ joined: b.joined, send: [s.send.p50, s.send.p95], decode: s.decode.p95, paint: s.paint.p50,
                 total: [s.total.p50, s.total.p95], n: s.perceive.n, totalBudget: s.total.budget, sum }};
    """)
    assert out["joined"] == 2 and out["n"] == 2
    assert out["send"] == [2, 9] and out["decode"] == 6 and out["paint"] == 6
    assert out["total"] == [77, 80]
    assert out["totalBudget"] == out["sum"] == 113


def test_latency_budget_carries_the_perception_beside_the_path():
    """The perception's wall time and the registration's age (``timing_ms.perception`` / ``registration_age``)
    are rows of their own, with their own budgets, not summed into the capture-to-glass total; null adds nothing."""
    js = (WEB_DIR / "js" / "budget.js").as_uri()
    out = run_module(f"""
        const {{ LatencyBudget, SIDE_MS }} = await import("{js}");
        const b = new LatencyBudget();
        const t = (pub, perception, age) => ({{ source: 1, queue: 2, perceive: 3, finish: 20, encode: 5, server: 31,
                                               published_ms: pub, perception, registration_age: age }});
        b.serverFrame(1, t(10031, 120, 150));
        b.pageFrame(1, {{ recvLocal: 10033, decodedLocal: 10036, drawLocal: 10040, captureMs: 10000 }});
        b.serverFrame(2, t(10064, null, null));
        b.pageFrame(2, {{ recvLocal: 10066, decodedLocal: 10069, drawLocal: 10073, captureMs: 10033 }});
        const s = b.summary();
        return {{ p: [s.perception.p50, s.perception.n, s.perception.budget], age: [s.registration_age.p95,
                 s.registration_age.budget], total: s.total.budget, side: SIDE_MS }};
    """)
    assert out["p"] == [120, 1, 100] and out["age"] == [150, 200]
    assert out["total"] == 113
