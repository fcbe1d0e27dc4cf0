"""``safear sim contact-eval``: the contact warning's lead time and false alarms on simulated frames
(pipeline/evaluation/contact_eval.py, docs/contact.md)."""

from __future__ import annotations

import argparse
import json

from server.cli import common
from server.cli.sim import GROUP


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = common.group(subparsers, "sim", **GROUP)
    p = sim.add_parser("contact-eval", formatter_class=common.HelpFormatter,
                       help="warning lead time before contact and false alarms per minute: TTC rule vs distance only")
    common.add_config(p)
    p.add_argument("--frames", type=int, default=300, help="simulated frames to run the pipeline on")
    p.add_argument("--start-frame", type=int, default=None,
                   help="first frame (default: 0 in the dwell scenario; in the task, the window with the most true "
                        "close passes, from the simulator's truth)")
    p.add_argument("--scale", type=float, default=None,
                   help="render scale of the native images (default: [sim] live_scale, 1/3)")
    p.add_argument("--min-contact-s", type=float, default=None,
                   help="a true contact lasts at least this, s (default: [study] collision_min_s, 1.0: N_c rule)")
    p.add_argument("--scenario", choices=("task", "dwell"), default=None,
                   help="simulated script (default: [sim] scenario, task): dwell = approaches and dwells near the "
                        "vessel with true contacts (docs/contact.md)")
    p.add_argument("--bag", default=None,
                   help="score a bag SafeAR exported (safear sim export --format rosbag) instead of simulating; "
                        "--frames then limits the replay (default: none: simulate)")
    p.add_argument("--on-truth", action="store_true",
                   help="score the rules on the TRUE distances (no rendering or perception): the rules' own "
                        "behaviour, apart from measurement error (default: off, the pipeline's distances)")
    p.add_argument("--previous", action="store_true",
                   help="also score the TTC rule as it was before its false-alarm tuning, on the same frames "
                        "(docs/contact.md; default: off)")
    p.add_argument("--json", action="store_true", help="print the tables as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_contact_eval)


def cmd_contact_eval(args: argparse.Namespace) -> int:
    from pipeline.evaluation.contact_eval import (
        evaluate_rules, format_table, run_bag_contact_eval, run_sim_contact_eval, truth_samples,
    )
    cfg = common.load_cfg(args)
    if args.scenario is not None:
        cfg = cfg.updated({"sim": {"scenario": args.scenario}})
    if args.frames < 2:
        raise SystemExit("--frames must be at least 2")
    if args.bag:
        try:
            samples = run_bag_contact_eval(cfg, args.bag, frames=args.frames, progress=not args.quiet)
        except ValueError as exc:
            raise SystemExit(f"contact-eval: {exc}") from None
        start = 0
    elif args.on_truth:
        samples, start = truth_samples(cfg, frames=args.frames, start_frame=args.start_frame)
    else:
        samples, start = run_sim_contact_eval(cfg, frames=args.frames, start_frame=args.start_frame,
                                              scale=args.scale, progress=not args.quiet)
    min_s = cfg.study.collision_min_s if args.min_contact_s is None else args.min_contact_s
    thr = cfg.study.collision_threshold_m
    tables = {
        f"true contacts: < {thr * 100:.1f} cm for >= {min_s:g} s (N_c rule)":
            evaluate_rules(samples, cfg.contact, previous=args.previous, threshold_m=thr,
                           min_duration_s=min_s),
        f"touches: < {thr * 100:.1f} cm, any duration":
            evaluate_rules(samples, cfg.contact, previous=args.previous, threshold_m=thr,
                           min_duration_s=0.0),
    }
    what = f"bag {args.bag}" if args.bag else f"scenario {cfg.sim.scenario}"
    if args.on_truth and not args.bag:
        what += ", rules on the TRUE distances"
    span = f"{what}, frames {start}..{start + len(samples) - 1} ({len(samples)} frames, " \
           f"{samples[-1].stamp_s - samples[0].stamp_s:.1f} s)"
    if args.json:
        print(json.dumps({"span": span, "tables": {title: [
            {"rule": s.rule, "contacts": s.contacts, "missed": s.missed, "lead_ms": s.lead_ms, "late_ms": s.late_ms,
             "false_alarms": s.false_alarms, "false_alarms_per_min": s.false_alarms_per_min,
             "warning_fraction": s.warning_fraction} for s in scores] for title, scores in tables.items()}},
            indent=2))
        return 0
    print(f"contact warning against simulator truth, {span}")
    for title, scores in tables.items():
        print()
        print(format_table(scores, title=title))
    return 0

