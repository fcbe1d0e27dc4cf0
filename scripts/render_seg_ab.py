#!/usr/bin/env python3
"""A/B of the overlay rendering and segmentation stages (issue 17): this tree's code against an older revision's,
interleaved in one process over the same recorded frames, with the pixel and mask differences.

    .venv/bin/python scripts/render_seg_ab.py [--old-rev 0579489] [--frames 40] [--reps 3]

The default pipeline runs ``--frames`` (+5 warm-up) simulated frames sequentially and records what its
renderer and segmenter were given. Then, for each recorded frame in turn, ``OverlayRenderer.__call__`` (both
eyes on one thread) and ``VesselSegmenter.__call__`` run once with the old revision's modules
(``pipeline/rendering/overlay.py``, ``pipeline/perception/segmentation.py``, read with ``git show``) and once
with this tree's, in alternating order, ``--reps`` times; it prints the median wall and CPU ms of each stage
(CPU time is the figure that survives a shared machine's load, the new/old ratio the one to quote), the load
average, and how many output pixels differ (max abs BGR difference) and the masks' IoU.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def old_module(rev: str, path: str, name: str, folder: Path):
    """The module at ``path`` as of git revision ``rev``, imported under ``name``."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], check=True, capture_output=True,
                         text=True).stdout
    file = folder / f"{name}.py"
    file.write_text(src)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def record(frames: int):
    """(renderer inputs, segmenter inputs, pipeline) of ``frames`` default-pipeline frames after 5 warm-up."""
    from pipeline.config import load_config
    from pipeline.runner import build_pipeline
    from pipeline.sources.sim import SimSource

    cfg = load_config()
    n = frames + 5
    source = SimSource(cfg, scale=1.0, frames=n)
    pipe = build_pipeline(cfg, source, concurrent=False)
    renders, segs = [], []
    renderer, segmenter = pipe.renderer, pipe.segmenter

    def spy_render(left, right, **kw):
        kw.pop("executor", None)
        renders.append(dict(left=left.copy(), right=right.copy(), **kw))
        return renderer(left, right, **kw)

    def spy_segment(bgr, native_bgr=None):
        segs.append(bgr.copy())
        return segmenter(bgr, native_bgr=native_bgr)

    pipe.renderer, pipe.segmenter = spy_render, spy_segment
    for _, frame in zip(range(n), source):
        pipe(frame)
    pipe.close()
    pipe.renderer, pipe.segmenter = renderer, segmenter
    return renders[5:], segs[5:], pipe


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--old-rev", default="0579489", help="git revision of the old code (default: the round's base)")
    p.add_argument("--frames", type=int, default=40, help="recorded frames (default: 40)")
    p.add_argument("--reps", type=int, default=3, help="passes over the frames (default: 3)")
    args = p.parse_args()

    import pipeline.perception.segmentation as new_seg
    import pipeline.rendering.overlay as new_overlay

    renders, segs, pipe = record(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        old_overlay = old_module(args.old_rev, "pipeline/rendering/overlay.py", "old_overlay", Path(tmp))
        old_seg = old_module(args.old_rev, "pipeline/perception/segmentation.py", "old_segmentation", Path(tmp))
    r0 = pipe.renderer
    render = {v: m.OverlayRenderer(pipe.rectified, pipe.calibration.T_lcam_ecm, r0.model, r0.cfg)
              for v, m in (("old", old_overlay), ("new", new_overlay))}
    segment = {v: m.VesselSegmenter(pipe.cfg.segmentation) for v, m in (("old", old_seg), ("new", new_seg))}
    times = {(s, v, k): [] for s in ("rendering", "segmentation") for v in ("old", "new") for k in ("wall", "cpu")}

    def timed(stage: str, variant: str, fn) -> None:
        t, c = time.perf_counter(), time.process_time()
        fn()
        times[(stage, variant, "wall")].append(time.perf_counter() - t)
        times[(stage, variant, "cpu")].append(time.process_time() - c)

    load0 = os.getloadavg()
    for rep in range(args.reps):
        for i, rec in enumerate(renders):
            kw = {k: v for k, v in rec.items() if k not in ("left", "right")}
            for v in (("old", "new") if (i + rep) % 2 == 0 else ("new", "old")):
                timed("rendering", v, lambda: render[v](rec["left"], rec["right"], **kw))
                timed("segmentation", v, lambda: segment[v](segs[i]))
    print(f"{args.reps} x {len(renders)} frames, old = {args.old_rev}, alternating order; load average "
          f"before {' '.join(f'{x:.2f}' for x in load0)}, after {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for stage in ("rendering", "segmentation"):
        for k in ("wall", "cpu"):
            o, n = (float(np.median(times[(stage, v, k)])) * 1e3 for v in ("old", "new"))
            print(f"{stage:13s} {k:4s} median ms: old {o:6.2f}  new {n:6.2f}  new/old {n / o:.3f}")
    differ = total = max_diff = 0
    ious = []
    for i, rec in enumerate(renders):
        kw = {k: v for k, v in rec.items() if k not in ("left", "right")}
        for a, b in zip(render["old"](rec["left"], rec["right"], **kw), render["new"](rec["left"], rec["right"], **kw)):
            d = np.abs(a.astype(int) - b.astype(int))
            differ += int(np.count_nonzero(d.max(axis=2)))
            max_diff = max(max_diff, int(d.max()))
            total += d.shape[0] * d.shape[1]
        ma, mb = segment["old"](segs[i]), segment["new"](segs[i])
        union = int((ma | mb).sum())
        ious.append(float((ma & mb).sum() / union) if union else 1.0)
    print(f"rendering: {differ} of {total} pixels differ ({differ / total:.2e}), max abs BGR difference {max_diff}; "
          f"segmentation: mask IoU min {min(ious):.6f}, {sum(x == 1.0 for x in ious)} of {len(ious)} masks identical")
    return 0


if __name__ == "__main__":
    sys.exit(main())
