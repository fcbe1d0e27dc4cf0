"""``safear stereo eval``: the paper's Table I (stereo depth accuracy and time) for any disparity method.

    safear stereo eval --builtin motorcycle                          Middlebury Motorcycle (scikit-image)
    safear stereo eval --data SERV-CT/ [--reference CT|RGB] [--noc]  SERV-CT in its published layout
    safear stereo eval --data sim_export/ [--frames N --stride S]    a ``safear sim export`` folder
    safear stereo eval --left L.png --right R.png --gt disp.pfm [--gt-scale S] [--gt-invalid V]
    ... [--method bm --method sgbm ...] [--json] [--results FILE] [--num-disparities N]

Methods default to all: ``bm``, ``sgbm``, ``sgbm_wls`` (``[disparity]`` settings of the config, search range
from the data unless ``--num-disparities``). ``--json`` prints ``{method: {epe_px, bad2_all, density,
ms_per_frame, [mae_mm, rmse_mm, ...]}}``. Mounted into ``safear`` by ``add_stereo_parsers``; also runnable as
``python -m server.stereo_cli ...``. Docs: docs/stereo.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Iterable


def available_methods(weights: Path | None = None) -> tuple[str, ...]:
    """The classical methods, ``sgbm_fill`` (SGBM + hole fill), and ``sgbm_net`` when its weights exist."""
    from pipeline.stereo.evaluate import CLASSICAL_METHODS
    from pipeline.stereo.refine import DEFAULT_WEIGHTS

    extra = ("sgbm_fill",) + (("sgbm_net",) if Path(weights or DEFAULT_WEIGHTS).is_file() else ())
    return CLASSICAL_METHODS + extra


def _factory(base, weights: Path | None, threads: int | None):
    from pipeline.stereo.evaluate import config_factory
    from pipeline.stereo.refine import FilledSgbm, LearnedDisparity

    classical = config_factory(base)

    def build(method: str, num_disparities: int):
        cfg = base.model_copy(update={"num_disparities": int(num_disparities)})
        if method == "sgbm_fill":
            return FilledSgbm(cfg)
        if method == "sgbm_net":
            try:
                return LearnedDisparity(cfg, weights=weights, threads=threads)
            except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is the user's data error
                from pipeline.stereo.datasets import StereoDataError

                raise StereoDataError(f"sgbm_net weights {weights or 'default'}: {exc}") from exc
        return classical(method, num_disparities)

    return build


def _samples(args: argparse.Namespace) -> tuple[Iterable, int | None, str]:
    from pipeline.stereo import datasets as ds

    given = [bool(args.data), bool(args.left or args.right or args.gt), bool(args.builtin)]
    if sum(given) != 1:
        raise ds.StereoDataError("give exactly one of --data DIR, --left/--right/--gt, --builtin NAME")
    if args.builtin:
        s = ds.load_builtin(args.builtin)
        return [s], 1, f"built-in {args.builtin} ({s.left.shape[1]}x{s.left.shape[0]})"
    if args.left or args.right or args.gt:
        if not (args.left and args.right and args.gt):
            raise ds.StereoDataError("a single pair needs all of --left, --right and --gt")
        s = ds.load_pair(args.left, args.right, args.gt, gt_scale=args.gt_scale, gt_invalid=args.gt_invalid,
                         focal_px=args.focal_px, baseline_m=args.baseline_m, doffs_px=args.doffs)
        return [s], 1, f"pair {args.left} ({s.left.shape[1]}x{s.left.shape[0]})"
    data = Path(args.data)
    if ds.is_sim_export(data):
        n_all = ds.sim_export_frames(data)
        n = len(range(args.start, n_all, args.stride))
        if args.frames is not None:
            n = min(n, args.frames)
        it = ds.load_sim_export(data, frames=args.frames, start=args.start, stride=args.stride)
        return it, n, f"simulator export {data} ({n} frames, start {args.start}, stride {args.stride})"
    if ds.is_servct(data):
        pairs = ds.servct_pairs(data)
        if args.frames is not None:
            pairs = pairs[: args.frames]
        it = (ds.load_servct_pair(e, s, reference=args.reference, noc=args.noc) for e, s in pairs)
        mode = "noc" if args.noc else "all reference pixels"
        return it, len(pairs), f"SERV-CT {data} ({len(pairs)} pairs, Reference_{args.reference}, {mode})"
    raise ds.StereoDataError(f"{data}: neither a SERV-CT folder nor a simulator export (dataset.json)")


def cmd_stereo_eval(args: argparse.Namespace) -> int:
    from pipeline.config import load_config
    from pipeline.stereo.datasets import StereoDataError
    from pipeline.stereo.evaluate import evaluate, format_table, summarise

    known = available_methods(args.weights)
    methods = list(dict.fromkeys(args.method or known))
    unknown = [m for m in methods if m not in known]
    if unknown:
        print(f"safear stereo eval: unknown method(s) {', '.join(unknown)} (known: {', '.join(known)})",
              file=sys.stderr)
        return 2
    nd = args.num_disparities
    if nd is not None and (nd <= 0 or nd % 16):
        print(f"safear stereo eval: --num-disparities must be a positive multiple of 16, got {nd}", file=sys.stderr)
        return 2
    if args.repeat < 1 or args.stride < 1 or args.start < 0 or (args.frames is not None and args.frames < 1):
        print("safear stereo eval: --repeat, --stride and --frames must be >= 1, --start >= 0", file=sys.stderr)
        return 2
    cfg = load_config(args.config)
    try:
        samples, total, what = _samples(args)
        factory = _factory(cfg.disparity, args.weights, args.threads)
        scores = evaluate(samples, methods, factory, num_disparities=args.num_disparities,
                          default_num_disparities=cfg.disparity.num_disparities, total=total,
                          repeat=args.repeat, progress=not args.quiet)
    except StereoDataError as exc:
        print(f"safear stereo eval: {exc}", file=sys.stderr)
        return 2
    summary = summarise(scores)
    if args.results:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(json.dumps({"data": what, "methods": summary}, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table(summary, title=f"Stereo depth evaluation: {what}"))
    return 0


def cmd_stereo_train(args: argparse.Namespace) -> int:
    import shlex

    from pipeline.stereo.train import StereoTrainConfig, train

    over = {k: getattr(args, k) for k in StereoTrainConfig.model_fields if getattr(args, k, None) is not None}
    cfg = StereoTrainConfig(**over)
    command = "safear stereo train " + " ".join(shlex.quote(a) for a in sys.argv[3:]) if sys.argv[1:3] == [
        "stereo", "train"] else ""
    record = train(cfg, args.out, sim_exports=args.sim, progress=not args.quiet, command=command)
    print(json.dumps(record, indent=2))
    return 0


def add_stereo_parsers(sub: argparse._SubParsersAction) -> None:
    """Mount ``stereo eval`` under the ``safear`` parser."""
    stereo = sub.add_parser("stereo", help="stereo depth benchmark (paper Table I)").add_subparsers(
        dest="stereo_command", required=True)
    p = stereo.add_parser("eval", help="score disparity methods against ground truth (docs/stereo.md)")
    p.add_argument("--config", type=Path, default=None, help="TOML file overriding config.toml defaults")
    src = p.add_argument_group("data (exactly one)")
    src.add_argument("--data", type=Path, default=None, help="SERV-CT root or a `safear sim export` folder")
    src.add_argument("--builtin", choices=["motorcycle"], default=None, help="built-in pair (scikit-image)")
    src.add_argument("--left", type=Path, default=None, help="rectified left image")
    src.add_argument("--right", type=Path, default=None, help="rectified right image")
    src.add_argument("--gt", type=Path, default=None, help="ground-truth disparity (PNG/TIFF/PFM/NPY)")
    p.add_argument("--gt-scale", type=float, default=1.0, help="stored GT value / disparity px (256 for 16-bit PNG)")
    p.add_argument("--gt-invalid", type=float, default=None,
                   help="stored GT value meaning 'no truth' (default 0 for integer files; non-finite always)")
    p.add_argument("--focal-px", type=float, default=None, help="single pair: focal length, px (enables depth)")
    p.add_argument("--baseline-m", type=float, default=None, help="single pair: baseline, m (enables depth)")
    p.add_argument("--doffs", type=float, default=0.0, help="single pair: cx_left - cx_right, px")
    p.add_argument("--reference", default="CT", help="SERV-CT reference: CT (default) or RGB")
    p.add_argument("--noc", action="store_true", help="SERV-CT: also exclude occluded / non-overlapping pixels")
    p.add_argument("--frames", type=int, default=None, help="at most this many pairs / frames")
    p.add_argument("--start", type=int, default=0, help="simulator export: first frame")
    p.add_argument("--stride", type=int, default=1, help="simulator export: every S-th frame")
    p.add_argument("--method", action="append", default=None, metavar="NAME",
                   help=f"method to score (repeatable; default all: {', '.join(available_methods())})")
    p.add_argument("--num-disparities", type=int, default=None,
                   help="search range for every pair, px (multiple of 16); default from the data")
    p.add_argument("--weights", type=Path, default=None, help="sgbm_net checkpoint (default: the committed one)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for sgbm_net (default 1)")
    p.add_argument("--repeat", type=int, default=1, help="time each method this many times per pair (median)")
    p.add_argument("--json", action="store_true", help="print {method: figures} as JSON")
    p.add_argument("--results", type=Path, default=None, help="also write the figures to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_stereo_eval)

    p = stereo.add_parser("train", help="train the sgbm_net refinement network on synthetic data (docs/stereo.md)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (.pt)")
    p.add_argument("--sim", type=Path, action="append", default=[], help="simulator export to add (repeatable)")
    for name, typ in (("seed", int), ("synth-pairs", int), ("val-pairs", int), ("sim-frames", int),
                      ("steps", int), ("batch", int), ("num-disparities", int), ("crop", int), ("lr", float), ("width", int),
                      ("stem", int), ("pool", int), ("loss-clip", float), ("valid-limit", float), ("threads", int),
                      ("max-minutes", float), ("smooth-radius", int), ("smooth-eps", float)):
        p.add_argument(f"--{name}", type=typ, default=None)
    p.add_argument("--residual-everywhere", dest="holes_only", action="store_false", default=None,
                   help="let the network correct SGBM's own pixels too (default: holes only)")
    p.add_argument("--smooth-gate", dest="smooth_gate", action="store_true", default=None,
                   help="learn a per-pixel gate between SGBM's pixels and their edge-aware smoothing")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_stereo_train)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="safear")
    add_stereo_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["stereo", *(argv if argv is not None else sys.argv[1:])])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
