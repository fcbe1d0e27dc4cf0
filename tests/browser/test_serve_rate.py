"""Issue 17's measurement: the real pipeline inside the console at camera rate, to one operator page in headless
Chromium (driven from a process of its own, ``page_probe.py``: Playwright's client must not share the console's
GIL) plus remote viewers (Python clients in their own process that receive and acknowledge every image,
``remote_viewers.py``), first on the built-in simulated source (its cached clip), then on a 30 fps ROS bag
recording made with the simulator's exporter (no simulator beside the pipeline).

Prints, per case: the pipeline's own fps, each viewer's per-eye fps and capture-to-receive p50/p95, the
page's display fps, capture-to-display p50/p95, the fraction of samples (every 100 ms) in which the page showed
NO DATA on an eye or a gauge (and why), the live latency budget (the page's budget card: telemetry
``timing_ms`` joined with the page's own legs; docs/console.md), the CPU used and the load average; saves
serve_rate_sim.png and serve_rate_rosbag.png (``$SAFEAR_ARTIFACTS``, default /tmp).

``SAFEAR_SERVE_TEST_S`` sets the measuring window (default 20 s; 60 s with ``SAFEAR_QUIET_MACHINE=1``),
``SAFEAR_SERVE_VIEWERS`` the remote viewers (8). With ``SAFEAR_QUIET_MACHINE=1`` the issue's goals are
asserted (>= 25 fps per eye for every viewer and the page, remote p95 <= 100 ms, page p95 <= 120 ms, NO DATA
< 2 %); otherwise a floor that still catches a console that stalls, backlogs or starves a viewer.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from console_live import (ARTIFACTS, CHROMIUM, QUIET_MACHINE, LiveConsole, cpu_seconds, cpu_used, free_port,
                          load_text)

pytestmark = [pytest.mark.browser, pytest.mark.slow]

WINDOW_S = float(os.environ.get("SAFEAR_SERVE_TEST_S", "60" if QUIET_MACHINE else "20"))
VIEWERS = int(os.environ.get("SAFEAR_SERVE_VIEWERS", "8"))
WARMUP_S = 3.0
RECORDING_FPS = 30.0

GOALS = {"fps": 25.0, "remote_p95_ms": 100.0, "page_p95_ms": 120.0, "no_data": 0.02}
"""Issue 17's goals, asserted with SAFEAR_QUIET_MACHINE=1."""
FLOOR = {"fps": 0.5, "remote_p95_ms": 3000.0, "page_p95_ms": 3000.0, "no_data": 1.0, "share": 0.5}
"""On a shared, loaded machine: frames keep coming to everyone, nothing backlogs (ages bounded), and every
viewer gets at least ``share`` of the frames the pipeline published (the fan-out keeps up)."""

@pytest.fixture(scope="module", autouse=True)
def _chromium():
    """The page runs in page_probe.py's own Chromium (not conftest's ``browser``): skip as that would."""
    if not CHROMIUM.exists():
        pytest.skip("Debian chromium not installed (/usr/bin/chromium)")
    pytest.importorskip("playwright", reason="playwright not installed")


@pytest.fixture(scope="module")
def serve_cfg(cfg):
    # The default staleness rule (200 ms): NO DATA is measured as an operator would see it.
    return cfg.updated({"server": {"stale_ms": 200}})


@pytest.fixture(scope="module")
def recording(cfg) -> Path:
    """A ROS 2 bag (the dVRK's format: CompressedImage JPEG pairs, kinematics, camera_info) of the simulated
    task at 640x360, 30 fps, long enough for the window; made with ``safear sim export --format rosbag`` once
    and kept in the cache folder (``pipeline.sources.sim_clip.cache_dir``), keyed like the simulator's clip."""
    from pipeline.sources.sim_clip import cache_dir, clip_key

    # The replay plays from the console's first read on, as a camera: it must outlast the pipeline's start (the
    # first frame's global registration), the viewers' warm-up and the window.
    frames = int(math.ceil((WINDOW_S + WARMUP_S + 30.0) * RECORDING_FPS))
    out = cache_dir() / "test-recordings" / f"bag-{clip_key(cfg, scale=1 / 3, frames=frames)}"
    if (out / "manifest.json").exists():
        return out
    shutil.rmtree(out, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [str(Path(sys.executable).with_name("safear")), "sim", "export", "--format", "rosbag", "--frames", str(frames),
           "--scale", str(1 / 3), "--out", str(out), "--quiet"]
    subprocess.run(cmd, check=True, timeout=1800, cwd=Path(__file__).resolve().parents[2])
    return out


def _viewers(console: LiveConsole, seconds: float) -> subprocess.Popen:
    url = console.url.replace("http://", "ws://") + "/ws/video?streams=overlay_left,overlay_right"
    script = Path(__file__).with_name("remote_viewers.py")
    return subprocess.Popen([sys.executable, str(script), url, "--viewers", str(VIEWERS), "--seconds", str(seconds),
                             "--warmup", "1.0"], stdout=subprocess.PIPE, text=True)


def _page_probe(console: LiveConsole, shot: str) -> subprocess.Popen:
    """The operator page in Chromium, driven from a process of its own (``page_probe.py`` says why)."""
    script = Path(__file__).with_name("page_probe.py")
    return subprocess.Popen([sys.executable, str(script), console.url + "/", "--screenshot",
                             str(ARTIFACTS / f"serve_rate_{shot}.png")],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _probe_line(probe: subprocess.Popen, timeout_s: float) -> dict:
    """The probe's next JSON line (fails with what it said when it ends or says nothing in time)."""
    box: list[str] = []
    reader = threading.Thread(target=lambda: box.append(probe.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    assert box and box[0].strip(), f"the page probe said nothing in {timeout_s:.0f} s (exit {probe.poll()})"
    msg = json.loads(box[0])
    assert "error" not in msg, f"page probe: {msg['error']} (page errors: {msg.get('errors')})"
    return msg


def _chromium_seconds(probe: subprocess.Popen) -> float:
    """CPU (user + system, s) used so far by the probe's Chromium processes (not its Python, not Playwright's
    driver: the browser's own cost, as on an operator's machine)."""
    import psutil

    total = 0.0
    for proc in psutil.Process(probe.pid).children(recursive=True):
        try:
            if "chrom" in proc.name() or "headless" in proc.name():
                c = proc.cpu_times()
                total += c.user + c.system
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return total


def _measure_case(console: LiveConsole, label: str, shot: str, *, ends_at: float | None = None) -> dict:
    """``ends_at``: the wall time by which the source will have run out (a recording replayed as a camera), so
    the window is shortened to fit (printed); None for an endless source."""
    import psutil

    deadline = time.time() + 240  # the clip's first render, the bag's index, the first global registration
    while console.state()["engine"]["frames"] < 10:
        state = console.state()["engine"]
        assert time.time() < deadline, f"no frames from the real pipeline: {state}"
        if state["state"] == "ended" and not QUIET_MACHINE:
            pytest.skip(f"the recording ended while the pipeline was starting ({load_text()}): nothing to measure "
                        "on this loaded machine")
        assert state["state"] not in ("error", "ended"), state
        time.sleep(0.5)
    probe = _page_probe(console, shot)
    try:
        _probe_line(probe, 120)  # {"ready": true}: the page draws
        window = WINDOW_S if ends_at is None else min(WINDOW_S, ends_at - time.time() - 3.0)
        if window < 8.0:
            msg = f"the recording has {window:.0f} s left once the pipeline is warm ({load_text()})"
            if not QUIET_MACHINE:
                pytest.skip(f"{msg}: nothing to measure on this loaded machine")
            raise AssertionError(msg)
        label = f"{label}, {window:.0f} s"
        viewers = _viewers(console, window)
        time.sleep(1.0 + WARMUP_S)  # the viewers connect and warm up (they count after their own 1 s)
        seconds = window - WARMUP_S
        engine0 = console.state()["engine"]
        frames0, perceived0 = engine0["frames"], (engine0.get("perception") or {}).get("frames", 0)
        vproc = psutil.Process(viewers.pid)
        cpu0, v0, c0, t0 = cpu_seconds(), sum(vproc.cpu_times()[:2]), _chromium_seconds(probe), time.perf_counter()
        probe.stdin.write(f"go {seconds}\n")
        probe.stdin.flush()
        time.sleep(seconds)
        cpu1, v1, c1 = cpu_seconds(), sum(vproc.cpu_times()[:2]), _chromium_seconds(probe)
        wall = time.perf_counter() - t0
        engine = console.state()["engine"]
        got = _probe_line(probe, 60)
        out, _ = viewers.communicate(timeout=window + 60)
        remote = json.loads(out)
    finally:
        if probe.poll() is None:
            try:
                probe.stdin.close()  # a probe still waiting for "go" reads EOF and ends
            except OSError:
                pass
            try:
                probe.wait(30)
            except subprocess.TimeoutExpired:
                probe.kill()
    snap, nd = got["snapshot"], got["no_data"]
    snap["cpu_server_s"], snap["cpu_sim_s"], snap["cpu_browser_s"] = cpu_used(cpu0, cpu1)
    snap["cpu_cores"] = (snap["cpu_server_s"] + snap["cpu_sim_s"] + snap["cpu_browser_s"]) / wall
    snap["window_s"] = wall
    frames = engine["frames"] - frames0
    pipeline_fps = frames / wall
    # [server] present = "every_frame": stages 2-5 run beside the presenter; their rate over the window
    perception = engine.get("perception")
    perception_fps = None if not perception else (perception["frames"] - perceived0) / wall
    result = {"label": label, "pipeline_fps": pipeline_fps, "perception_fps": perception_fps, "engine": engine,
              "page": snap, "no_data": nd, "remote": remote, "budget": got["budget"], "errors": got["errors"],
              "frames": frames, "viewers_cores": (v1 - v0) / wall, "chromium_cores": (c1 - c0) / wall}
    _print(result)
    return result


def _print(r: dict) -> None:
    page, nd, lat = r["page"], r["no_data"], r["page"]["latency"]
    frac = nd["any"] / max(nd["n"], 1)
    perc = r["engine"].get("perception")
    presented = (f"presented {r['pipeline_fps']:.1f} fps (present = {r['engine'].get('present')}), perception "
                 f"{r['perception_fps']:.1f} /s ({perc['perception_ms']:.0f} ms each, {perc['errors']} errors)"
                 if r.get("perception_fps") is not None else f"pipeline {r['pipeline_fps']:.1f} fps")
    print(f"\n[{r['label']}] {presented} (engine meter {r['engine']['fps']:.1f}, dropped "
          f"{r['engine']['dropped']}); {load_text()}; console, sources and browsers used {page['cpu_cores']:.2f} cores")
    print(f"  operator page: display {page['window_fps']:.1f} fps per eye; capture-to-display p50 {lat['p50']:.0f} ms, "
          f"p95 {lat['p95']:.0f} ms, max {lat['max']:.0f} ms over {lat['n']} images; NO DATA {100 * frac:.1f} % of "
          f"{nd['n']} samples (eyes {nd['eyes']}, gauges {nd['gauges']}: {nd['reasons']})")
    if nd.get("at_ms"):  # when, in the window: a burst at one moment reads differently from a steady trickle
        print("  NO DATA samples at (s into the window): " + ", ".join(f"{t / 1e3:.1f}" for t in nd["at_ms"][:30]))
    # Where the CPU went (less load-dependent than the rates): the console process per published frame (loop,
    # pipeline, encoder, server, viser), Chromium and the viewers' process per frame and in cores. The rate the
    # machine's cores would allow if nothing else ran lies between: all of the console's, Chromium's and the
    # viewers' CPU per frame (as if the browsers' cost all scaled with the frame rate: pessimistic) and the
    # console's alone on the cores the browsers leave at their present use (optimistic). Estimates, not
    # measurements; under contention CPU time per frame is if anything inflated.
    cores = os.cpu_count() or 1
    n = max(r["frames"], 1)
    console_ms = page["cpu_server_s"] * 1e3 / n
    chromium_cores = r["chromium_cores"]
    chromium_ms = chromium_cores * page["window_s"] * 1e3 / n
    viewers_ms = r["viewers_cores"] * page["window_s"] * 1e3 / n
    low = cores * 1e3 / max(console_ms + chromium_ms + viewers_ms, 1e-6)
    high = max(cores - chromium_cores - r["viewers_cores"], 0.0) * 1e3 / max(console_ms, 1e-6)
    print(f"  CPU per frame: console {console_ms:.0f} ms, Chromium {chromium_ms:.0f} ms ({chromium_cores:.2f} cores), "
          f"{len(r['remote']['viewers'])} viewers {viewers_ms:.1f} ms ({r['viewers_cores']:.2f} cores) -> "
          f"{low:.1f} .. {high:.1f} fps on {cores} idle cores (estimate)")
    for i, v in enumerate(r["remote"]["viewers"]):
        if "error" in v:
            print(f"  viewer {i}: {v['error']}")
            continue
        eyes = "; ".join(f"{name.split('_')[1]} {s['fps']:.1f} fps, p50 {s['age_ms']['p50']:.0f} / p95 "
                         f"{s['age_ms']['p95']:.0f} ms" for name, s in sorted(v["streams"].items()))
        print(f"  viewer {i}: {eyes}")
    legs = r["remote"]["viewers"][0]["streams"].get("overlay_left") if "streams" in r["remote"]["viewers"][0] else None
    if legs:
        print("  viewer 0 left legs (p50/p95 ms): capture->processed {:.0f}/{:.0f}, processed->sent {:.0f}/{:.0f}, "
              "sent->received {:.0f}/{:.0f}".format(
                  legs["capture_to_processed_ms"]["p50"], legs["capture_to_processed_ms"]["p95"],
                  legs["processed_to_sent_ms"]["p50"], legs["processed_to_sent_ms"]["p95"],
                  legs["sent_to_received_ms"]["p50"], legs["sent_to_received_ms"]["p95"]))
    if r["budget"]:
        # the side rows (present = "every_frame"): the perception's wall time and the registration's age
        print("  latency budget (page, p50/p95 ms; perception and registration_age beside the path): " + ", ".join(
            f"{k} {v['p50']:.1f}/{v['p95']:.1f}" for k, v in r["budget"].items() if v and v.get("p50") is not None))


def _check(r: dict) -> None:
    bar = GOALS if QUIET_MACHINE else FLOOR
    page, nd = r["page"], r["no_data"]
    assert not r["errors"], r["errors"]
    assert page["video"]["seqErrors"] == 0
    # every leg of the latency budget is measured live (server legs joined with the page's by seq)
    assert r["budget"] and all(r["budget"][k]["n"] > 0 for k in ("source", "queue", "perceive", "finish", "encode",
                                                                  "send", "decode", "paint", "total")), r["budget"]
    assert page["window_fps"] >= bar["fps"], f"page {page['window_fps']:.1f} fps < {bar['fps']}"
    assert page["latency"]["p95"] <= bar["page_p95_ms"]
    assert nd["n"] > 0
    if bar["no_data"] < 1.0:
        assert nd["any"] / nd["n"] < bar["no_data"], f"NO DATA in {nd['any']} of {nd['n']} samples: {nd['reasons']}"
    published = r["pipeline_fps"]
    for i, v in enumerate(r["remote"]["viewers"]):
        assert "error" not in v, f"viewer {i}: {v.get('error')}"
        assert v["seq_errors"] == 0
        assert set(v["streams"]) == {"overlay_left", "overlay_right"}, v["streams"].keys()
        for name, s in v["streams"].items():
            assert s["fps"] >= bar["fps"], f"viewer {i} {name}: {s['fps']:.1f} fps"
            assert s["age_ms"]["p95"] <= bar["remote_p95_ms"], f"viewer {i} {name}: p95 {s['age_ms']['p95']:.0f} ms"
            if not QUIET_MACHINE:
                assert s["fps"] >= FLOOR["share"] * published, f"viewer {i} {name}: {s['fps']:.1f} of {published:.1f} fps"


def test_serve_rate_on_the_simulated_source(serve_cfg, browser_static):
    console = LiveConsole(serve_cfg, port=free_port(), static_dir=browser_static, source="sim").start()
    try:
        r = _measure_case(console, f"serve, simulated source (clip), 1 page + {VIEWERS} viewers", "sim")
    finally:
        console.stop()
    _check(r)


@pytest.mark.timeout(1800)  # the first run exports the recording (~70 ms of CPU a frame, 1590-2790 frames)
def test_serve_rate_on_a_30fps_recording(serve_cfg, browser_static, recording):
    # As the export's manifest replays it: its calibration (camera, hand-eye, hand-hand) and pre-op model.
    manifest = json.loads((recording / "manifest.json").read_text())
    cfg = serve_cfg.updated({"camera": {"calibration": str(recording / manifest["calibration"])},
                             "registration": {"preop_mesh": str(recording / manifest["preop"]),
                                              "preop_units": manifest["preop_units"]}})
    # the replay starts with the console's first read, after this; it lasts the manifest's frames at 30 fps
    ends_at = time.time() + manifest["frames"] / manifest["fps"]
    console = LiveConsole(cfg, port=free_port(), static_dir=browser_static, source=f"rosbag:{recording}").start()
    try:
        assert console.loop.source_spec is None or console.loop.source_spec.startswith("rosbag:")
        r = _measure_case(console, f"serve, 30 fps ROS bag replay, 1 page + {VIEWERS} viewers", "rosbag",
                          ends_at=ends_at)
    finally:
        console.stop()
    _check(r)
