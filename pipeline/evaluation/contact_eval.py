"""How early and how often the contact warning fires, scored against ground truth (the simulator's distances).

A *true contact* is the paper's N_c rule (``server.study.metrics.collision_episodes``, the one
implementation): the TRUE distance under ``threshold_m`` (0.5 cm) for at least ``min_duration_s`` (1 s).
For each true contact and each warning rule:

- *lead time* = onset of the contact - onset of the warning run that is on at that onset, ms (0 when the
  warning comes on at the very frame of contact); a contact with no warning on at its onset is *missed*.
- a *false alarm* is a warning run during which, and for ``grace_s`` after it, the true distance never drops
  under ``threshold_m`` (warning about a brief touch shorter than 1 s is not false: it did touch).
False alarms are counted over both instruments and divided by the run's duration in minutes.

Rules compared on the same measured distances (what the pipeline computed, not the truth):
- ``distance only``: the gauge's red rule, measured distance < danger_m, frame by frame;
- ``distance + hysteresis``: ``ContactPredictor`` with the TTC rule off (t_warn_s = t_release_s = 0);
- ``TTC + distance``: ``ContactPredictor`` as configured (what SafeAR shows);
- ``TTC, previous rule`` (only with ``previous=``): the TTC rule as it was before its false alarms were
  measured and tuned (``PREVIOUS_RULE``: fixed 0.8 mm noise, 1 cm zone, 0.5 s horizon, no confirmation), on
  the same samples, so that a before/after table comes from one run.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.distance.contact import ContactConfig, ContactMonitor
from pipeline.types import InstrumentDistance


PREVIOUS_RULE = {"distance_sigma_m": 0.0008, "adaptive_noise": False, "warn_zone_m": 0.010, "t_warn_s": 0.5,
                 "t_release_s": 0.75, "ttc_confirm_frames": 1}
"""``[contact]`` changes that give the TTC rule before its tuning (docs/contact.md, "False alarms")."""


@dataclass
class RuleScore:
    """One warning rule's score over one or more instruments' traces."""

    rule: str
    contacts: int = 0
    """True contacts (N_c rule)."""
    missed: int = 0
    """True contacts with no warning on at their onset."""
    lead_ms: list[float] = field(default_factory=list)
    """Lead time of each warned contact, ms."""
    late_ms: list[float] = field(default_factory=list)
    """Of the missed contacts: how long after the onset a warning came on while the contact lasted, ms (a
    missed contact that was never warned about adds nothing here)."""
    false_alarms: int = 0
    minutes: float = 0.0
    """Duration of the run, min (not per instrument)."""
    warning_fraction: float = 0.0
    """Fraction of instrument-frames under warning."""

    @property
    def false_alarms_per_min(self) -> float:
        return self.false_alarms / self.minutes if self.minutes > 0 else float("nan")

    @property
    def median_lead_ms(self) -> float:
        return float(np.median(self.lead_ms)) if self.lead_ms else float("nan")

    @property
    def median_late_ms(self) -> float:
        return float(np.median(self.late_ms)) if self.late_ms else float("nan")

    @property
    def min_lead_ms(self) -> float:
        return float(np.min(self.lead_ms)) if self.lead_ms else float("nan")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of the True runs of a (N,) bool array."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def true_contacts(
    t: np.ndarray, d_true: np.ndarray, *, threshold_m: float = 0.005, min_duration_s: float = 1.0
) -> list[int]:
    """Onset indices of the true contacts of one instrument (the paper's N_c rule, study metrics' episodes)."""
    from server.study.metrics import TIME_TOLERANCE_S, collision_episodes

    return [i for i, _, dur in collision_episodes(t, d_true, threshold_m=threshold_m)
            if dur >= min_duration_s - TIME_TOLERANCE_S]


def score_trace(
    t: np.ndarray,
    d_true: np.ndarray,
    warning: np.ndarray,
    *,
    rule: str = "",
    threshold_m: float = 0.005,
    min_duration_s: float = 1.0,
    grace_s: float = 0.5,
) -> RuleScore:
    """Score one instrument's warnings against its true distances.

    Args:
        t: (N,) s, frame stamps in order. d_true: (N,) m, true distance (NaN where the truth is unknown).
        warning: (N,) bool, the rule's warning state per frame (NO DATA counts as no warning).
    """
    t = np.asarray(t, float)
    d_true = np.asarray(d_true, float)
    warning = np.asarray(warning, bool)
    if not (t.shape == d_true.shape == warning.shape) or t.ndim != 1:
        raise ValueError(f"t, d_true, warning must be (N,) arrays, got {t.shape}, {d_true.shape}, {warning.shape}")
    out = RuleScore(rule=rule)
    onsets = true_contacts(t, d_true, threshold_m=threshold_m, min_duration_s=min_duration_s)
    runs = _runs(warning)
    out.contacts = len(onsets)
    for i in onsets:
        run = next(((a, b) for a, b in runs if a <= i < b), None)
        if run is None:
            out.missed += 1
            below_from = np.isfinite(d_true[i:]) & (d_true[i:] < threshold_m)
            end = i + (int(np.argmin(below_from)) if not below_from.all() else len(below_from))
            later = next((a for a, _ in runs if i < a < end), None)
            if later is not None:
                out.late_ms.append(float(t[later] - t[i]) * 1e3)
        else:
            out.lead_ms.append(float(t[i] - t[run[0]]) * 1e3)
    below = np.isfinite(d_true) & (d_true < threshold_m)
    for a, b in runs:
        until = t[b - 1] + grace_s
        window = (t >= t[a]) & (t <= until)
        if not below[window].any():
            out.false_alarms += 1
    out.minutes = float(t[-1] - t[0]) / 60.0 if len(t) > 1 else 0.0
    out.warning_fraction = float(warning.mean()) if len(warning) else 0.0
    return out


def pooled(rule: str, scores: Sequence[RuleScore]) -> RuleScore:
    """Several instruments' scores of one rule over the same run (minutes are the run's, not summed)."""
    out = RuleScore(rule=rule)
    for s in scores:
        out.contacts += s.contacts
        out.missed += s.missed
        out.lead_ms += s.lead_ms
        out.late_ms += s.late_ms
        out.false_alarms += s.false_alarms
        out.minutes = max(out.minutes, s.minutes)
    out.warning_fraction = float(np.mean([s.warning_fraction for s in scores])) if scores else 0.0
    return out


@dataclass
class ContactSample:
    """What the evaluation keeps of one frame: stamp, freshness, measured distances and true distances."""

    stamp_s: float
    fresh: bool
    psm1: InstrumentDistance
    psm2: InstrumentDistance
    true_psm1_m: float
    true_psm2_m: float


def evaluate_rules(samples: Iterable[ContactSample], cfg: ContactConfig, *, previous: bool = False,
                   **score_kw) -> list[RuleScore]:
    """The three rules (module docstring), and the previous TTC rule with ``previous``, on one run's samples,
    pooled over both instruments."""
    samples = list(samples)
    if len(samples) < 2:
        raise ValueError("need at least two frames to evaluate warnings")
    t = np.array([s.stamp_s for s in samples])
    truth = {"psm1": np.array([s.true_psm1_m for s in samples]), "psm2": np.array([s.true_psm2_m for s in samples])}
    measured = {k: np.array([getattr(s, k).distance_m if s.fresh else math.nan for s in samples]) for k in truth}
    rules: dict[str, dict[str, np.ndarray]] = {
        "distance only": {k: np.nan_to_num(measured[k], nan=np.inf) < cfg.danger_m for k in truth}}
    variants = [("distance + hysteresis", cfg.model_copy(update={"t_warn_s": 0.0, "t_release_s": 0.0})),
                ("TTC + distance", cfg)]
    if previous:
        variants.append(("TTC, previous rule", cfg.model_copy(update=PREVIOUS_RULE)))
    for name, c in variants:
        mon = ContactMonitor(c)
        states = [mon(s.stamp_s, s.psm1, s.psm2, fresh=s.fresh) for s in samples]
        rules[name] = {"psm1": np.array([a.warning for a, _ in states]),
                       "psm2": np.array([b.warning for _, b in states])}
    return [pooled(name, [score_trace(t, truth[k], w[k], rule=name, **score_kw) for k in truth])
            for name, w in rules.items()]


def format_table(scores: Sequence[RuleScore], *, title: str = "") -> str:
    """A plain-text table: contacts, warned, missed, lead time (median, min) ms, false alarms, per minute."""
    head = f"{'rule':<24}{'contacts':>9}{'missed':>8}{'lead med ms':>13}{'lead min ms':>13}" \
           f"{'late med ms':>13}{'false al.':>10}{'FA/min':>8}{'warn %':>8}"
    lines = [title] if title else []
    lines += [head, "-" * len(head)]
    for s in scores:
        med = "-" if math.isnan(s.median_lead_ms) else f"{s.median_lead_ms:.0f}"
        mn = "-" if math.isnan(s.min_lead_ms) else f"{s.min_lead_ms:.0f}"
        late = "-" if math.isnan(s.median_late_ms) else f"{s.median_late_ms:.0f}"
        lines.append(f"{s.rule:<24}{s.contacts:>9}{s.missed:>8}{med:>13}{mn:>13}{late:>13}{s.false_alarms:>10}"
                     f"{s.false_alarms_per_min:>8.2f}{100 * s.warning_fraction:>8.1f}")
    return "\n".join(lines)


def busiest_window(source, frames: int, *, threshold_m: float = 0.005) -> int:
    """Start frame of the ``frames``-long window of a ``SimSource``'s task with the most frames under
    ``threshold_m`` (true distance, either instrument; ties: most frames under 2 x threshold), found from the
    simulator's truth alone (no rendering). The simulated task's close passes are a few short episodes in
    three minutes; a 300-frame evaluation placed at frame 0 would contain none."""
    n = int(source.total_frames)
    frames = min(frames, n)
    d = np.array([min(source.truth_distances(source.state(i))) for i in range(n)])
    score = (d < threshold_m).astype(float) * 1e6 + (d < 2 * threshold_m)
    window = np.convolve(score, np.ones(frames), mode="valid")
    return int(np.argmax(window))


def samples_from_results(results: Iterable) -> list[ContactSample]:
    """``ContactSample``s from ``FrameResult``s with simulator truth (frames without truth are skipped).
    A frame is fresh when none of its inputs is stale or missing (the runner's own rule)."""
    from pipeline.types import INPUT_MISSING

    out = []
    for r in results:
        if r.truth is None:
            continue
        out.append(ContactSample(float(r.stamp_s), not (r.status & INPUT_MISSING), r.psm1, r.psm2,
                                 float(r.truth.psm1_distance_m), float(r.truth.psm2_distance_m)))
    return out


def run_sim_contact_eval(
    cfg, *, frames: int = 300, start_frame: int | None = None, scale: float | None = None, progress: bool = True
) -> tuple[list[ContactSample], int]:
    """Run the full pipeline (no rendering of overlays) over ``frames`` simulated frames from ``start_frame``
    (None: ``busiest_window``) and return the samples and the start frame used."""
    from tqdm import tqdm

    from pipeline.runner import build_pipeline
    from pipeline.sources.sim import SimSource

    probe = SimSource(cfg, scale=cfg.sim.live_scale if scale is None else scale, truth_images=False)
    if start_frame is None:
        # The dwell scenario is laid out so that any window holds contacts: it starts at its beginning.
        start_frame = 0 if cfg.sim.scenario == "dwell" else busiest_window(probe, frames,
                                                                            threshold_m=cfg.contact.danger_m)
    frames = min(frames, probe.total_frames - start_frame)
    source = SimSource(cfg, scale=cfg.sim.live_scale if scale is None else scale, frames=frames,
                       start_frame=start_frame, truth_images=False)
    with build_pipeline(cfg, source, render=False) as pipe:
        results = tqdm(pipe.stream(source), total=frames, disable=not progress, desc="contact-eval", unit="frame")
        samples = samples_from_results(results)
    return samples, start_frame


def run_bag_contact_eval(cfg, bag_dir, *, frames: int | None = None, progress: bool = True) -> list[ContactSample]:
    """Replay a bag SafeAR exported (``safear sim export --format rosbag``: the held-out style of input) through
    the whole pipeline, as its manifest's replay command does (``rosbag:DIR``, its ``hand_eye.json``,
    ``hand_hand.json`` and ``preop.stl``), and pair each frame with the bag's ``truth.parquet`` row of the same
    ``stamp_ns`` (the left image's header stamp). Frames without a truth row are dropped; when no frame
    matches, ValueError (an empty table would read as "no contact", which it is not)."""
    from pathlib import Path

    import pandas as pd
    from tqdm import tqdm

    from pipeline.runner import build_pipeline
    from pipeline.types import INPUT_MISSING
    from pipeline.sources.factory import open_source
    from pipeline.sources.overrides import load_matrix_overrides

    bag = Path(bag_dir)
    truth_file = bag / "truth.parquet"
    if not truth_file.is_file():
        raise ValueError(f"{bag} has no truth.parquet: not a SafeAR export, nothing to score against")
    truth = pd.read_parquet(truth_file)
    by_stamp = {int(ns): (float(d1), float(d2)) for ns, d1, d2 in
                zip(truth["stamp_ns"], truth["psm1_distance_m"], truth["psm2_distance_m"])}
    overrides = {}
    if (bag / "preop.stl").is_file():
        cfg = cfg.updated({"registration": {"preop_mesh": str(bag / "preop.stl"), "preop_units": "mm"}})
    if (bag / "hand_eye.json").is_file() and (bag / "hand_hand.json").is_file():
        overrides = load_matrix_overrides(hand_eye=bag / "hand_eye.json", hand_hand=bag / "hand_hand.json")
    source = open_source(f"rosbag:{bag}", cfg, frames=frames)
    out: list[ContactSample] = []
    with build_pipeline(cfg, source, render=False, matrix_overrides=overrides, strict_preop=True) as pipe:
        total = getattr(source, "num_frames", None)
        for r in tqdm(pipe.stream(source), total=total, disable=not progress, desc="contact-eval bag", unit="frame"):
            t = by_stamp.get(int(r.stamp_ns)) if r.stamp_ns is not None else None
            if t is None:
                continue
            out.append(ContactSample(float(r.stamp_s), not (r.status & INPUT_MISSING), r.psm1, r.psm2, *t))
    if len(out) < 2:
        raise ValueError(f"only {len(out)} replayed frames of {bag} matched truth.parquet by stamp_ns")
    return out


def truth_samples(cfg, *, frames: int = 300, start_frame: int | None = None) -> tuple[list[ContactSample], int]:
    """Samples whose *measured* distance is the simulator's true distance (no rendering, no perception): the
    warning rules' own behaviour, apart from any measurement error. The instruments' closest points are not
    given, so the TTC filter runs on the distance alone (no kinematic rate)."""
    from pipeline.sources.sim import SimSource

    source = SimSource(cfg, scale=cfg.sim.live_scale, truth_images=False)
    if start_frame is None:
        start_frame = 0 if cfg.sim.scenario == "dwell" else busiest_window(source, frames,
                                                                            threshold_m=cfg.contact.danger_m)
    end = min(source.total_frames, start_frame + frames)
    out = []
    for i in range(start_frame, end):
        d1, d2 = source.truth_distances(source.state(i))
        out.append(ContactSample(i / source.fps, True, InstrumentDistance(distance_m=d1, source="mesh"),
                                 InstrumentDistance(distance_m=d2, source="mesh"), d1, d2))
    return out, start_frame
