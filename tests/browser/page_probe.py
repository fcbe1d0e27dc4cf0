"""The operator page for the serve-rate test, driven from a process of its own: headless Chromium on the
console's default page, its NO DATA sampler and its stats over one measuring window.

    python tests/browser/page_probe.py URL --screenshot out.png [--viewport 1600x1000]

Protocol (one JSON object per stdout line): the probe opens the page and, once it has drawn frames, prints
``{"ready": true}``; it then waits for a line ``go SECONDS`` on stdin (the test sends it when its remote viewers
are warm), measures for SECONDS and prints ``{"snapshot", "no_data", "budget", "errors"}``.
A page that never draws prints ``{"error": ...}``.

Why a process of its own: Playwright's client is told of every WebSocket message the page sends or receives
(``frameReceived`` / ``frameSent``: ~150 a second here, two video streams, telemetry and the acks) and handles
them in the Python thread that drives the page, in a burst whenever that thread next speaks to the browser
(1.3 s of CPU for a 20 s backlog, measured). Inside the console's process that burst took the GIL from the
console and paused its publication for 100-340 ms at a time, which the page rightly showed as NO DATA: an
artefact of the harness, since an operator's browser costs the console nothing of the kind. Here the client
also waits with ``page.wait_for_timeout``, so it handles those events as they come, not in a burst.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from console_live import CHROMIUM, CHROMIUM_ARGS  # noqa: E402

READY = ("window.safearStats && window.safearStats.video.sides.left && "
         "window.safearStats.video.sides.left.frames > 10")

NO_DATA_SAMPLER = """(windowMs) => {
  // Every 100 ms for windowMs: does the page show NO DATA on an eye or a gauge, and why (the gauge's reason).
  const nd = { n: 0, any: 0, eyes: 0, gauges: 0, reasons: {}, at_ms: [] };
  window.__noData = nd;
  const t0 = performance.now();
  clearInterval(window.__noDataTimer);
  window.__noDataTimer = setInterval(() => {
    const t = performance.now() - t0;
    if (t > windowMs) { clearInterval(window.__noDataTimer); return; }
    const s = window.safearStats, stale = s.stale, g = s.gauges;
    nd.n += 1;
    const eye = stale.left || stale.right;
    let gauge = false;
    for (const k of ["psm1", "psm2"]) {
      if (g[k] && g[k].mm === null) {
        gauge = true;
        const why = String(g[k].reason || "unknown").split(" (")[0];
        nd.reasons[why] = (nd.reasons[why] || 0) + 1;
      }
    }
    if (eye) nd.eyes += 1;
    if (gauge) nd.gauges += 1;
    if (eye || gauge) { nd.any += 1; nd.at_ms.push(Math.round(t)); }
  }, 100);
}"""


def _emit(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("url", help="the console's page, http://127.0.0.1:PORT/")
    ap.add_argument("--screenshot", type=Path, required=True, help="PNG of the page at the end of the window")
    ap.add_argument("--viewport", default="1600x1000", help="WIDTHxHEIGHT px")
    ap.add_argument("--ready-timeout", type=float, default=60.0, help="s for the page to draw its first frames")
    args = ap.parse_args()
    width, height = (int(v) for v in args.viewport.split("x"))

    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            try:
                page.goto(args.url)
                page.wait_for_function(READY, timeout=args.ready_timeout * 1e3, polling=100)
            except Exception as exc:
                _emit({"error": f"the page did not load or drew no frames in {args.ready_timeout:.0f} s: {exc}",
                       "errors": errors})
                return 1
            _emit({"ready": True})
            line = sys.stdin.readline().split()
            if len(line) != 2 or line[0] != "go":
                _emit({"error": f"expected 'go SECONDS', got {line!r}"})
                return 2
            window_ms = float(line[1]) * 1e3
            page.evaluate("window.safearStats.reset(); window.__measureT0 = performance.now()")
            page.evaluate(NO_DATA_SAMPLER, window_ms)
            page.wait_for_timeout(window_ms)  # handles Playwright's events as they come (see the docstring)
            snap, elapsed_ms = page.evaluate("[window.safearStats.snapshot(), performance.now() - window.__measureT0]")
            no_data = page.evaluate("clearInterval(window.__noDataTimer), window.__noData")
            budget = page.evaluate("window.safearStats.budget || null")
            sides = snap["video"]["sides"].values()
            snap["window_fps"] = min((s["frames"] for s in sides), default=0) * 1000.0 / elapsed_ms
            snap["max_gap_ms"] = max((s.get("maxGapMs", 0) for s in sides), default=0)
            args.screenshot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.screenshot))  # the latency budget card included
            _emit({"snapshot": snap, "no_data": no_data, "budget": budget, "errors": errors})
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
