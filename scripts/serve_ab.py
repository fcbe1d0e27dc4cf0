#!/usr/bin/env python3
"""A/B of the console's loop without a browser (issue 17): the real pipeline on a source, with and without
frame-level overlap, with the simulator rendered live or played from its cached clip, and presenting every frame
(``[server] present = "every_frame"``, the ``+present`` cases) against every stage per published frame.

    .venv/bin/python scripts/serve_ab.py [--seconds 20] [--source sim] [--cases clip+overlap,clip,live+overlap,live]
    .venv/bin/python scripts/serve_ab.py --cases clip+present,clip+overlap,clip+present,clip+overlap

Each case runs ``PerceptionLoop`` (as ``safear serve`` does) with one subscriber wanting both overlay streams,
so the JPEGs are encoded as for a page, for ``--seconds`` after a warm-up, and prints: the pipeline's fps,
capture-to-published p50/p95 (ms) and each leg (``FrameTiming``), and the CPU each process used per published
frame (this process: loop, pipeline, encoder; the simulator's child process when it renders live) - CPU per
frame is the load-independent figure on a shared machine. Cases run one after the other in one process.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _cpu(proc) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def run_case(cfg, source: str, *, overlap: bool, clip: bool, seconds: float, warmup: float,
             present: str = "perceived") -> dict:
    import psutil

    from server.console.loop import PerceptionLoop

    cfg = cfg.updated({"sim": {"live_clip_s": cfg.sim.live_clip_s if clip else 0.0}})
    loop = PerceptionLoop(cfg, source, overlap=overlap, present=present).start()
    aio = asyncio.new_event_loop()
    sub = loop.subscribe(aio, frozenset({"overlay_left", "overlay_right"}))
    try:
        loop.initial_open.result(timeout=600)
        deadline = time.time() + 300
        while loop.status()["frames"] < 10:
            if time.time() > deadline or loop.state in ("error", "ended"):
                raise RuntimeError(f"no frames: {loop.status()}")
            time.sleep(0.2)
        time.sleep(warmup)
        me = psutil.Process()
        kids = [p for p in me.children(recursive=True) if "pipeline.sources.process" in " ".join(p.cmdline())]
        c0, k0 = _cpu(me), sum(_cpu(p) for p in kids)
        st0 = loop.status()
        f0, t0, p0 = st0["frames"], time.time(), (st0.get("perception") or {}).get("frames", 0)
        timings, last = [], None
        while time.time() - t0 < seconds:
            p = loop.latest
            if p is not None and p is not last and p.timing is not None:
                timings.append(p.timing.json())
                last = p
            time.sleep(0.003)
        wall = time.time() - t0
        frames = loop.status()["frames"] - f0
        c1, k1 = _cpu(me), sum(_cpu(p) for p in kids)
        status = loop.status()
        perceived = (status.get("perception") or {}).get("frames", 0) - p0
    finally:
        loop.unsubscribe(sub)
        loop.stop()
        aio.close()
    legs = {k: (float(np.percentile([t[k] for t in timings], 50)), float(np.percentile([t[k] for t in timings], 95)))
            for k in ("source", "queue", "perceive", "finish", "encode", "server")} if timings else {}
    return {"fps": frames / wall, "frames": frames, "legs": legs, "cpu_console_ms": (c1 - c0) * 1e3 / max(frames, 1),
            "cpu_sim_ms": (k1 - k0) * 1e3 / max(frames, 1), "dropped": status["dropped"],
            "overlap": status.get("overlap"), "perception_fps": perceived / wall if present == "every_frame" else None,
            "no_data": _no_data(timings), "age": _pct([t.get("registration_age") for t in timings])}


def _pct(values) -> tuple[float, float] | None:
    v = [x for x in values if x is not None]
    return (float(np.percentile(v, 50)), float(np.percentile(v, 95))) if v else None


def _no_data(timings) -> float:
    """Fraction of published frames whose registration was too old or absent (REGISTRATION_STALE)."""
    ages = [t.get("registration_age") for t in timings]
    return float(np.mean([a is None or a > 200.0 for a in ages])) if ages else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="measuring window per case, s")
    ap.add_argument("--warmup", type=float, default=3.0, help="after the first 10 frames, before measuring, s")
    ap.add_argument("--source", default="sim", help="source spec (sim, rosbag:PATH, ...)")
    ap.add_argument("--cases", default="clip+overlap,clip,live+overlap,live",
                    help="comma-separated: clip|live (the simulator's clip or live rendering), +overlap (every stage "
                         "per frame, overlapped) or +present (present every frame, perceive beside it); neither: "
                         "every stage per frame, serially")
    ap.add_argument("--config", default=None, help="config.toml to use (default: the repository's)")
    args = ap.parse_args()
    from pipeline.config import load_config

    cfg = load_config(args.config)
    for case in args.cases.split(","):
        clip = not case.startswith("live")
        overlap = case.endswith("+overlap")
        present = "every_frame" if case.endswith("+present") else "perceived"
        r = run_case(cfg, args.source, overlap=overlap, clip=clip, seconds=args.seconds, warmup=args.warmup,
                     present=present)
        one, five, _ = os.getloadavg()
        legs = ", ".join(f"{k} {a:.0f}/{b:.0f}" for k, (a, b) in r["legs"].items())
        print(f"[{args.source} {case}] pipeline {r['fps']:.1f} fps ({r['frames']} frames, dropped {r['dropped']}); "
              f"p50/p95 ms: {legs}; CPU per frame: console {r['cpu_console_ms']:.0f} ms, simulator process "
              f"{r['cpu_sim_ms']:.0f} ms; load {one:.1f} {five:.1f} on {os.cpu_count()} CPUs", flush=True)
        if r["perception_fps"] is not None:
            age = r["age"] or (float("nan"), float("nan"))
            print(f"    perception {r['perception_fps']:.1f} /s; registration age p50/p95 {age[0]:.0f}/{age[1]:.0f} ms; "
                  f"{100 * r['no_data']:.1f} % of published frames NO DATA (registration stale)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
