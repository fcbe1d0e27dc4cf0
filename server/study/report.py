"""The study report: the paper's Table V (means per modality + Wilcoxon signed-rank test), its user-result
box plots and SUS figure, as Markdown, PNG/SVG and CSV.

Which sessions count: for every subject and modality, the session of the LAST round (the paper analysed the
last of three rounds to avoid the learning curve; ``round=N`` picks round N instead) among the sessions that
were stopped and have samples (an ``interrupted`` session - its recording process died - is listed, not
analysed). Metrics are over what the subject could see (``metrics`` module doc): NO DATA samples are excluded
and their count is in the per-subject table; timeline anomalies (segments, backwards steps) are listed.
Each Table V row states its effective n (zero differences dropped), the zero method and a warning when no p
below 0.05 is possible (``stats`` module doc). A subject enters the paired tests only with a session in BOTH modalities;
SUS pairs need a questionnaire for both (the newest per subject and modality).

More than the paper's two modalities (Haptic, AR+Haptic: ``modalities`` module): Table V stays the paper's
Control vs AR, and a second table compares every pair of the modalities that were run, per metric: Wilcoxon
signed-rank over the subjects who did both, p adjusted with Holm's step-down method over that metric's pairs
(the family: one question per metric, "which feedback differs", as many tests as pairs), plus a Friedman test
over the subjects who did all of them when three or more were run.

Units: the database holds metres and seconds; the report shows cm and s like the paper's Table V.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.jsonsafe import finite_or_none
from server.study.force import ForceSummary, session_force_for
from server.study.metrics import SessionMetrics, session_metrics
from server.study.modalities import LABELS, MODALITIES, PAPER_PAIR
from server.study.stats import (
    HOLM,
    ZERO_METHOD,
    Omnibus,
    PairedTest,
    PairwiseComparison,
    friedman,
    pairwise_holm,
    wilcoxon_paired,
)
from server.study.store import SessionInfo, StudyStore

RoundChoice = int | Literal["last"]


@dataclass(frozen=True)
class MetricSpec:
    key: str
    label: str
    """Paper's name, e.g. "Minimum distance D_min"."""
    symbol: str
    unit: str
    """Report unit ("cm", "s" or "")."""
    attr: str
    """``SessionMetrics`` field (SI)."""
    scale: float
    """SI -> report unit."""
    decimals: int


METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("d_min", "Minimum distance", "D_min", "cm", "d_min_m", 100.0, 4),
    MetricSpec("d_mean", "Mean distance", "D_mean", "cm", "d_mean_m", 100.0, 4),
    MetricSpec("n_c", "Collision number", "N_c", "", "n_collisions", 1.0, 1),
    MetricSpec("s_p", "Overall path", "S_p", "cm", "path_length_m", 100.0, 2),
    MetricSpec("t_exe", "Execution time", "T_exe", "s", "execution_time_s", 1.0, 2),
)
FORCE_FIGURES: tuple[str, ...] = ("peak_n", "mean_on_n", "on_s", "impulse_ns")
"""The force figures the report shows per modality and session (``ForceSummary`` fields: N, N, s, N s)."""
SUS_KEY = "sus"
PLOT_NAMES: tuple[str, ...] = ("user_results", *(f"box_{m.key}" for m in METRICS), "sus", "modalities")
MODALITY_LABEL = {**LABELS, "ar": "AR (Experiment)"}
_COLOURS = {"control": "#8c9bb0", "ar": "#3cb371", "haptic": "#d98c3c", "ar_haptic": "#8a5cc2"}
STARS_LEGEND = "ns: 0.05 < p ≤ 1, \\*: 0.01 < p ≤ 0.05, \\*\\*: 0.001 < p ≤ 0.01, \\*\\*\\*: 0.0001 < p ≤ 0.001, \\*\\*\\*\\*: p ≤ 0.0001"


def _study_cfg(cfg: Any):
    """``StudyConfig`` from a ``SafeARConfig``, a ``StudyConfig`` or None (defaults)."""
    if cfg is None:
        from pipeline.config import StudyConfig

        return StudyConfig()
    return getattr(cfg, "study", cfg)


def _risk_m(cfg: Any) -> float:
    """The risk area, m: ``[overlay] risk_m`` of a ``SafeARConfig`` (the gauges' RA, defined once), the default
    for a ``StudyConfig`` or None."""
    overlay = getattr(cfg, "overlay", None)
    if overlay is None:
        from pipeline.rendering.overlay import OverlayConfig

        overlay = OverlayConfig()
    return float(overlay.risk_m)


def session_metrics_for(store: StudyStore, session_id: int, cfg: Any = None) -> SessionMetrics:
    """The five metrics of one stored session, with ``[study]``'s thresholds, over what the subject could
    see: each sample's displayed distance follows from its stored status flags (``server.sessions.shown_mask``,
    the console's own rule), so NO DATA samples are excluded and counted. Per timeline segment (metrics doc)."""
    from server.sessions import shown_mask

    scfg = _study_cfg(cfg)
    arr = store.session_arrays(session_id)
    return session_metrics(
        arr.t_s,
        arr.psm1_distance_m,
        arr.psm2_distance_m,
        arr.psm1_tip_ecm,
        arr.psm2_tip_ecm,
        risk_m=_risk_m(cfg),
        collision_threshold_m=scfg.collision_threshold_m,
        collision_min_s=scfg.collision_min_s,
        psm1_shown=shown_mask(arr.psm1_distance_m, arr.status, "psm1"),
        psm2_shown=shown_mask(arr.psm2_distance_m, arr.status, "psm2"),
        segment=arr.segment,
    )


@dataclass
class SubjectRow:
    subject_id: str
    sessions: dict[str, SessionInfo] = field(default_factory=dict)
    metrics: dict[str, SessionMetrics] = field(default_factory=dict)
    sus: dict[str, float] = field(default_factory=dict)
    forces: dict[str, ForceSummary] = field(default_factory=dict)
    """Per modality: the commanded force of the analysed session (server/study/force.py)."""

    @property
    def paired(self) -> bool:
        return "control" in self.metrics and "ar" in self.metrics

    @property
    def sus_paired(self) -> bool:
        return "control" in self.sus and "ar" in self.sus


@dataclass
class StudyResults:
    """Everything the report shows. ``tests`` is keyed by metric key and ``"sus"``."""

    subjects: list[SubjectRow]
    tests: dict[str, PairedTest]
    round: RoundChoice
    thresholds: dict[str, float]
    excluded: list[str]
    database: str
    generated_at: str
    modalities: dict[str, list[str]] = field(default_factory=dict)
    """Per metric key (and "sus"): the modalities that were run (with a value for someone), in report order."""
    comparisons: dict[str, list[PairwiseComparison]] = field(default_factory=dict)
    """Per metric key (and "sus"): every pair of those modalities, Holm-corrected within the metric."""
    omnibus: dict[str, Omnibus] = field(default_factory=dict)

    @property
    def modalities_run(self) -> list[str]:
        run = {m for mods in self.modalities.values() for m in mods}
        return [m for m in MODALITIES if m in run]

    @property
    def beyond_paper(self) -> bool:
        """A modality other than Control and AR was run: the all-modalities comparison is reported."""
        return bool(set(self.modalities_run) - set(PAPER_PAIR))

    def by_subject(self, key: str) -> dict[str, dict[str, float]]:
        """subject -> modality -> value (report units) of a metric or SUS, for every analysed session."""
        out: dict[str, dict[str, float]] = {}
        for row in self.subjects:
            if key == SUS_KEY:
                vals = dict(row.sus)
            else:
                spec = _spec(key)
                vals = {m: float(getattr(met, spec.attr)) * spec.scale for m, met in row.metrics.items()}
            vals = {m: v for m, v in vals.items() if math.isfinite(v)}
            if vals:
                out[row.subject_id] = vals
        return out

    def comparison_rows(self) -> list[dict[str, Any]]:
        """The all-modalities table: one row per metric and pair, with labels and the report's digits."""
        rows = []
        for key, label, unit, decimals in _keys():
            for c in self.comparisons.get(key, []):
                d = c.to_dict()
                d.update(label=label, unit=unit, decimals=decimals, label_a=LABELS[c.a], label_b=LABELS[c.b],
                         text={"a": _fmt(d["mean_a"], decimals), "b": _fmt(d["mean_b"], decimals),
                               "p": "–" if d["p_value"] is None else _fmt_p(d["p_value"]),
                               "p_holm": "–" if d["p_holm"] is None else _fmt_p(d["p_holm"])})
                rows.append(d)
        return rows

    def values(self, key: str, modality: str, *, paired_only: bool = True) -> list[float]:
        """Per-subject values of a metric (report units) or SUS, in subject order."""
        out = []
        for row in self.subjects:
            if key == SUS_KEY:
                if (row.sus_paired or not paired_only) and modality in row.sus:
                    out.append(row.sus[modality])
                continue
            spec = _spec(key)
            if (row.paired or not paired_only) and modality in row.metrics:
                out.append(float(getattr(row.metrics[modality], spec.attr)) * spec.scale)
        return out

    def table(self) -> list[dict[str, Any]]:
        """Table V rows (five metrics, then SUS): label, unit, means, SDs, p, stars, n."""
        rows = []
        for spec in METRICS:
            rows.append(_table_row(spec.key, f"{spec.label} {spec.symbol}", spec.unit, spec.decimals, self.tests[spec.key]))
        rows.append(_table_row(SUS_KEY, "SUS score", "", 1, self.tests[SUS_KEY]))
        return rows

    def to_dict(self) -> dict[str, Any]:
        return {
            "generated_at": self.generated_at,
            "database": self.database,
            "round": self.round,
            "thresholds": self.thresholds,
            "n_subjects": len(self.subjects),
            "n_paired": sum(r.paired for r in self.subjects),
            "n_sus_paired": sum(r.sus_paired for r in self.subjects),
            "table": self.table(),
            "subjects": [_subject_dict(r) for r in self.subjects],
            "excluded": list(self.excluded),
            "modalities": self.modalities_run,
            "labels": {m: MODALITY_LABEL[m] for m in MODALITIES},
            "beyond_paper": self.beyond_paper,
            "correction": HOLM,
            "comparisons": self.comparison_rows(),
            "omnibus": [o.to_dict() for o in self.omnibus.values()],
            "force": self.force_table(),
        }

    def force_table(self) -> list[dict[str, Any]]:
        """Per modality run: mean over its analysed sessions of each force figure (N, s, N s), the sessions with
        a force record, and how many (master, sample) records had no known force."""
        out = []
        for modality in MODALITIES:
            sums = [r.forces[modality] for r in self.subjects if modality in r.forces]
            if not sums:
                continue
            known = [f for f in sums if f.n_recorded]
            row: dict[str, Any] = {"modality": modality, "label": LABELS[modality], "sessions": len(sums),
                                   "recorded_sessions": len(known),
                                   "unknown_records": int(sum(f.n_unknown for f in sums))}
            for key in FORCE_FIGURES:
                vals = [getattr(f, key) for f in known if math.isfinite(getattr(f, key))]
                row[key] = finite_or_none(float(np.mean(vals))) if vals else None
            out.append(row)
        return out


def _keys() -> list[tuple[str, str, str, int]]:
    """(key, label, unit, decimals) of the five metrics and SUS, in table order."""
    return [(m.key, f"{m.label} {m.symbol}", m.unit, m.decimals) for m in METRICS] + [(SUS_KEY, "SUS score", "", 1)]


def _spec(key: str) -> MetricSpec:
    for spec in METRICS:
        if spec.key == key:
            return spec
    raise KeyError(f"unknown metric {key!r}; one of {[m.key for m in METRICS]} or 'sus'")


def _table_row(key: str, label: str, unit: str, decimals: int, test: PairedTest) -> dict[str, Any]:
    return {
        "key": key,
        "label": label,
        "unit": unit,
        "decimals": decimals,
        "control_mean": finite_or_none(test.mean_control),
        "ar_mean": finite_or_none(test.mean_ar),
        "control_sd": finite_or_none(test.sd_control),
        "ar_sd": finite_or_none(test.sd_ar),
        "statistic": finite_or_none(test.statistic),
        "p_value": finite_or_none(test.p_value),
        "stars": test.stars,
        "n": test.n,
        "n_effective": test.n_effective,
        "zero_method": test.zero_method,
        "min_p": test.min_p,
        "warning": test.warning,
        # The strings report.md prints, so that the coordinator page shows exactly the same digits.
        "text": {
            "control": _fmt(finite_or_none(test.mean_control), decimals),
            "ar": _fmt(finite_or_none(test.mean_ar), decimals),
            "p": "–" if finite_or_none(test.p_value) is None else _fmt_p(test.p_value),
        },
    }


def _n_cell(row: dict[str, Any]) -> str:
    """``n``, or ``n (effective n)`` when the test dropped pairs with a zero difference."""
    n, eff = row["n"], row["n_effective"]
    return str(n) if eff == n or n == 0 else f"{n} ({eff})"


def _subject_dict(row: SubjectRow) -> dict[str, Any]:
    out: dict[str, Any] = {"subject_id": row.subject_id, "paired": row.paired}
    for modality in MODALITIES:
        if modality not in PAPER_PAIR and modality not in row.sessions and modality not in row.sus:
            continue  # the haptic modalities appear only where they were run
        s = row.sessions.get(modality)
        m = row.metrics.get(modality)
        out[modality] = None if s is None else {
            "session_id": s.id,
            "round": s.round,
            **{spec.key: finite_or_none(float(getattr(m, spec.attr)) * spec.scale) for spec in METRICS},
            "sus": row.sus.get(modality),
            "n_samples": m.n_samples,
            "no_data_psm1": m.no_data_psm1,
            "no_data_psm2": m.no_data_psm2,
            "n_segments": m.n_segments,
            "n_clock_steps": m.n_clock_steps,
        }
        if s is None and modality in row.sus:
            out[modality] = {"sus": row.sus[modality]}
    return out


def select_sessions(sessions: list[SessionInfo], round: RoundChoice = "last") -> dict[tuple[str, str], SessionInfo]:
    """The analysed session per ``(subject, modality)``: stopped, with samples, of the chosen round."""
    chosen: dict[tuple[str, str], SessionInfo] = {}
    for s in sessions:
        if s.open or s.sample_count == 0 or s.end_reason == "interrupted":
            continue
        if round != "last" and s.round != round:
            continue
        key = (s.subject_id, s.modality)
        best = chosen.get(key)
        if best is None or (s.round, s.id) > (best.round, best.id):
            chosen[key] = s
    return chosen


def analyse_study(store: StudyStore, cfg: Any = None, *, round: RoundChoice = "last", progress: bool = False) -> StudyResults:
    """Compute every session's metrics, pair the subjects and run the Wilcoxon tests."""
    from tqdm import tqdm

    scfg = _study_cfg(cfg)
    sessions = store.list_sessions()
    chosen = select_sessions(sessions, round)
    rows: dict[str, SubjectRow] = {}
    for (subject, modality), info in tqdm(
        sorted(chosen.items()), desc="session metrics", unit="session", disable=not progress
    ):
        row = rows.setdefault(subject, SubjectRow(subject))
        row.sessions[modality] = info
        row.metrics[modality] = session_metrics_for(store, info.id, cfg)
        row.forces[modality] = session_force_for(store, info.id, cfg)
    for (subject, modality), rec in store.latest_sus().items():
        rows.setdefault(subject, SubjectRow(subject)).sus[modality] = rec.score
    subjects = [rows[k] for k in sorted(rows)]
    excluded = []
    for row in subjects:
        missing = [MODALITY_LABEL[m] for m in ("control", "ar") if m not in row.metrics]
        if missing:
            excluded.append(f"{row.subject_id}: no analysed {' or '.join(missing)} session (not in the paired tests)")
    interrupted = [s for s in sessions if s.end_reason == "interrupted"]
    if interrupted:
        excluded.append(
            "sessions interrupted (their recording process died; not analysed): "
            + ", ".join(f"{s.id} ({s.subject_id}, {s.modality})" for s in interrupted)
        )
    for row in subjects:
        for modality, m in row.metrics.items():
            if m.n_clock_steps or m.n_segments > 1:
                excluded.append(
                    f"{row.subject_id} {MODALITY_LABEL[modality]} (session {row.sessions[modality].id}): timeline in "
                    f"{m.n_segments} segments ({m.n_clock_steps} backwards time steps inside a segment); metrics "
                    "computed per segment, T_exe is the sum of the segments (still analysed)"
                )
    open_sessions = [s for s in sessions if s.open]
    if open_sessions:
        excluded.append(
            "sessions never stopped (not analysed): " + ", ".join(f"{s.id} ({s.subject_id}, {s.modality})" for s in open_sessions)
        )
    results = StudyResults(
        subjects=subjects,
        tests={},
        round=round,
        thresholds={
            "risk_m": _risk_m(cfg),
            "collision_threshold_m": scfg.collision_threshold_m,
            "collision_min_s": scfg.collision_min_s,
        },
        excluded=excluded,
        database=repr(store),
        generated_at=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
    )
    for key in [m.key for m in METRICS] + [SUS_KEY]:
        results.tests[key] = wilcoxon_paired(results.values(key, "control"), results.values(key, "ar"))
        values = results.by_subject(key)
        run = [m for m in MODALITIES if any(m in v for v in values.values())]
        results.modalities[key] = run
        results.comparisons[key] = pairwise_holm(key, values, run)
        if len(run) >= 3:
            results.omnibus[key] = friedman(key, values, run)
    return results


# ------------------------------------------------------------------------------------ plots


def _new_figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    return fig


def _spread(values: list[float], step: float = 0.045, limit: float = 0.2) -> np.ndarray:
    """Horizontal offsets that put equal values (e.g. collision counts) side by side, centred; 0 for unique ones."""
    out = np.zeros(len(values))
    groups: dict[float, list[int]] = {}
    for k, v in enumerate(values):
        if math.isfinite(v):
            groups.setdefault(round(v, 9), []).append(k)
    for members in groups.values():
        m = len(members)
        offsets = (np.arange(m) - (m - 1) / 2) * min(step, 2 * limit / max(m - 1, 1))
        out[members] = offsets
    return out


def _draw_box(ax, results: StudyResults, key: str, title: str, unit: str) -> None:
    control = results.values(key, "control")
    ar = results.values(key, "ar")
    test = results.tests[key]
    data = [control, ar]
    if any(len(d) for d in data):
        box = ax.boxplot(
            [d if d else [np.nan] for d in data],
            positions=[1, 2],
            widths=0.5,
            patch_artist=True,
            showmeans=True,
            meanprops={"marker": "^", "markerfacecolor": "white", "markeredgecolor": "black", "markersize": 6},
            medianprops={"color": "black"},
            showfliers=False,  # every subject is drawn as a dot already
        )
        for patch, modality in zip(box["boxes"], ("control", "ar")):
            patch.set_facecolor(_COLOURS[modality])
            patch.set_alpha(0.8)
        xc, xa = 1 + _spread(control), 2 + _spread(ar)  # equal values (counts) side by side, not on top
        for x0, c, x1, a in zip(xc, control, xa, ar):  # paired subjects: one line each
            ax.plot([x0, x1], [c, a], color="0.55", lw=0.7, alpha=0.7, zorder=3)
        ax.scatter(xc, control, s=12, color="0.2", zorder=4)
        ax.scatter(xa, ar, s=12, color="0.2", zorder=4)
        values = [v for v in control + ar if math.isfinite(v)]
        if values:
            lo, hi = min(values), max(values)
            span = (hi - lo) or max(abs(hi), 1.0) * 0.1
            y = hi + 0.08 * span
            ax.plot([1, 1, 2, 2], [y, y + 0.03 * span, y + 0.03 * span, y], color="black", lw=0.8)
            p = "n/a" if test.p_value != test.p_value else f"p = {_fmt_p(test.p_value)}"
            ax.text(1.5, y + 0.05 * span, f"{test.stars}\n{p}", ha="center", va="bottom", fontsize=8)
            ax.set_ylim(lo - 0.1 * span, hi + 0.35 * span)
    else:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
    ax.set_xticks([1, 2], ["Control", "AR"])
    ax.set_xlim(0.4, 2.6)
    ax.set_title(title, fontsize=10)
    if unit:
        ax.set_ylabel(unit)
    ax.grid(axis="y", alpha=0.3)


def plot_metric(results: StudyResults, key: str):
    """One metric's box plot (Control vs AR, paired subjects joined, Wilcoxon stars); a matplotlib Figure."""
    spec = _spec(key)
    fig = _new_figure(3.2, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    _draw_box(ax, results, key, f"{spec.label} ${_tex(spec.symbol)}$", spec.unit)
    fig.tight_layout()
    return fig


def plot_user_results(results: StudyResults):
    """The paper's user-result figure: the five metrics' box plots side by side."""
    fig = _new_figure(15.0, 3.8)
    for k, spec in enumerate(METRICS):
        ax = fig.add_subplot(1, len(METRICS), k + 1)
        _draw_box(ax, results, spec.key, f"{spec.label} ${_tex(spec.symbol)}$", spec.unit)
    n = sum(r.paired for r in results.subjects)
    fig.suptitle(f"User study: Control vs AR ({n} paired subjects, Wilcoxon signed-rank test)", fontsize=11)
    fig.tight_layout()
    return fig


def plot_sus(results: StudyResults):
    """The SUS figure: every subject's score in both modalities, with each modality's mean."""
    rows = [r for r in results.subjects if r.sus]
    fig = _new_figure(max(5.0, 0.55 * len(rows) + 2.5), 3.8)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(rows))
    width = 0.38
    handles = []
    for off, modality in ((-width / 2, "control"), (width / 2, "ar")):
        vals = [r.sus.get(modality, np.nan) for r in rows]
        handles.append(ax.bar(x + off, vals, width, color=_COLOURS[modality], label=MODALITY_LABEL[modality],
                              edgecolor="0.3", lw=0.5))
    for modality in ("control", "ar"):
        finite = [v for v in (r.sus.get(modality, np.nan) for r in rows) if v == v]
        if finite:
            mean = float(np.mean(finite))
            handles.append(ax.axhline(mean, color=_COLOURS[modality], ls="--", lw=1.2,
                                      label=f"{MODALITY_LABEL[modality]} mean {mean:.1f}"))
    test = results.tests[SUS_KEY]
    p = "n/a" if test.p_value != test.p_value else _fmt_p(test.p_value)
    ax.set_xticks(x, [r.subject_id for r in rows], rotation=45 if len(rows) > 8 else 0, fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_xlim(-0.6, max(len(rows), 1) - 0.4)
    ax.set_ylabel("SUS score (0-100)")
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    ax.set_title(f"SUS score per subject (Wilcoxon p = {p}, {test.stars}, n = {test.n})", fontsize=10)
    # The legend (bars and the dashed means) below the axes, where it covers no bar.
    fig.set_layout_engine("constrained")
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles) if len(rows) >= 6 else 2,
               fontsize=8, frameon=False, handlelength=1.6, columnspacing=1.2)
    return fig


def _draw_modalities(ax, results: StudyResults, key: str, title: str, unit: str) -> None:
    """Box per modality run (subjects joined across modalities), brackets over the Holm-significant pairs."""
    mods = results.modalities.get(key, [])
    values = results.by_subject(key)
    if not mods:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
        ax.set_title(title, fontsize=10)
        return
    pos = {m: k + 1 for k, m in enumerate(mods)}
    data = [[v[m] for v in values.values() if m in v] for m in mods]
    box = ax.boxplot([d if d else [np.nan] for d in data], positions=list(pos.values()), widths=0.55,
                     patch_artist=True, showmeans=True, showfliers=False, medianprops={"color": "black"},
                     meanprops={"marker": "^", "markerfacecolor": "white", "markeredgecolor": "black", "markersize": 5})
    for patch, m in zip(box["boxes"], mods):
        patch.set_facecolor(_COLOURS[m])
        patch.set_alpha(0.8)
    for v in values.values():  # one line per subject through the modalities it did
        xs = [pos[m] for m in mods if m in v]
        ax.plot(xs, [v[m] for m in mods if m in v], color="0.6", lw=0.6, alpha=0.6, zorder=3)
        ax.scatter(xs, [v[m] for m in mods if m in v], s=8, color="0.2", zorder=4)
    finite = [x for d in data for x in d if math.isfinite(x)]
    if finite:
        lo, hi = min(finite), max(finite)
        span = (hi - lo) or max(abs(hi), 1.0) * 0.1
        y = hi + 0.06 * span
        shown = [c for c in results.comparisons.get(key, []) if math.isfinite(c.p_holm) and c.p_holm <= 0.05]
        for c in shown:
            x0, x1 = pos[c.a], pos[c.b]
            ax.plot([x0, x0, x1, x1], [y, y + 0.03 * span, y + 0.03 * span, y], color="black", lw=0.7)
            ax.text((x0 + x1) / 2, y + 0.035 * span, c.stars_holm, ha="center", va="bottom", fontsize=8)
            y += 0.12 * span
        ax.set_ylim(lo - 0.1 * span, max(y, hi + 0.1 * span) + 0.05 * span)
    ax.set_xticks(list(pos.values()), [LABELS[m].replace("+", "+\n") for m in mods], fontsize=8)
    ax.set_xlim(0.4, len(mods) + 0.6)
    ax.set_title(title, fontsize=10)
    if unit:
        ax.set_ylabel(unit)
    ax.grid(axis="y", alpha=0.3)


def plot_modalities(results: StudyResults):
    """Every modality that was run, per metric and SUS: boxes, subjects joined, brackets with Holm-adjusted
    stars over the pairs with p_holm <= 0.05."""
    fig = _new_figure(16.0, 4.0)
    keys = _keys()
    for k, (key, label, unit, _) in enumerate(keys):
        ax = fig.add_subplot(1, len(keys), k + 1)
        spec = None if key == SUS_KEY else _spec(key)
        title = "SUS score" if spec is None else f"{spec.label} ${_tex(spec.symbol)}$"
        _draw_modalities(ax, results, key, title, unit)
    mods = ", ".join(LABELS[m] for m in results.modalities_run) or "none"
    fig.suptitle(f"All modalities run ({mods}): pairwise Wilcoxon signed-rank, Holm-corrected per metric", fontsize=11)
    fig.tight_layout()
    return fig


def make_figure(results: StudyResults, name: str):
    """One of ``PLOT_NAMES`` as a matplotlib Figure."""
    if name == "user_results":
        return plot_user_results(results)
    if name == "modalities":
        return plot_modalities(results)
    if name == "sus":
        return plot_sus(results)
    if name in PLOT_NAMES and name.startswith("box_"):
        return plot_metric(results, name[4:])
    raise KeyError(f"unknown plot {name!r}; one of {', '.join(PLOT_NAMES)}")


def figure_bytes(fig, fmt: Literal["png", "svg"] = "png") -> bytes:
    if fmt not in ("png", "svg"):
        raise ValueError(f"plot format must be png or svg, got {fmt!r}")
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt)
    return buf.getvalue()


def render_plot(results: StudyResults, name: str, fmt: Literal["png", "svg"] = "png") -> bytes:
    """One of ``PLOT_NAMES`` as PNG or SVG bytes."""
    if fmt not in ("png", "svg"):
        raise ValueError(f"plot format must be png or svg, got {fmt!r}")
    return figure_bytes(make_figure(results, name), fmt)


def _tex(symbol: str) -> str:
    base, _, sub = symbol.partition("_")
    return f"{base}_{{\\mathrm{{{sub}}}}}" if sub else base


def _fmt_p(p: float) -> str:
    return f"{p:.4f}" if p >= 0.0001 else f"{p:.1e}"


def _fmt(x: float | None, decimals: int) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{decimals}f}"


# ---------------------------------------------------------------------------------- writing


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def write_csvs(results: StudyResults, out_dir: Path) -> list[Path]:
    """``summary.csv`` (Table V + SUS), ``subjects.csv`` (per subject and modality) and ``sus.csv``."""
    out_dir = Path(out_dir)
    summary = out_dir / "summary.csv"
    _write_csv(
        summary,
        ["metric", "unit", "control_mean", "control_sd", "ar_mean", "ar_sd", "wilcoxon_statistic", "p_value", "stars",
         "n_pairs", "n_effective", "zero_method", "min_possible_p", "warning"],
        [[r["label"], r["unit"], r["control_mean"], r["control_sd"], r["ar_mean"], r["ar_sd"], r["statistic"],
          r["p_value"], r["stars"], r["n"], r["n_effective"], r["zero_method"], r["min_p"], r["warning"] or ""]
         for r in results.table()],
    )
    comparisons = out_dir / "comparisons.csv"
    _write_csv(
        comparisons,
        ["metric", "unit", "modality_a", "modality_b", "n_pairs", "n_effective", "mean_a", "sd_a", "mean_b", "sd_b",
         "wilcoxon_statistic", "p_value", "p_holm", "stars_holm", "family_size", "warning"],
        [[r["label"], r["unit"], r["a"], r["b"], r["n"], r["n_effective"], r["mean_a"], r["sd_a"], r["mean_b"],
          r["sd_b"], r["statistic"], r["p_value"], r["p_holm"], r["stars_holm"], r["family_size"], r["warning"] or ""]
         for r in results.comparison_rows()],
    )
    per_subject = out_dir / "subjects.csv"
    header = ["subject_id", "modality", "session_id", "round", "paired", "n_samples"]
    header += [f"{m.key}_{m.unit}" if m.unit else m.key for m in METRICS] + ["sus", "no_data_psm1", "no_data_psm2",
                                                                          "n_segments"]
    rows = []
    for row in results.subjects:
        for modality in MODALITIES:
            s, m = row.sessions.get(modality), row.metrics.get(modality)
            if s is None and modality not in row.sus:
                continue
            rows.append(
                [row.subject_id, modality, s.id if s else None, s.round if s else None, row.paired,
                 m.n_samples if m else None]
                + [(finite_or_none(float(getattr(m, spec.attr)) * spec.scale) if m else None) for spec in METRICS]
                + [row.sus.get(modality)]
                + ([m.no_data_psm1, m.no_data_psm2, m.n_segments] if m else [None, None, None])
            )
    _write_csv(per_subject, header, rows)
    force = out_dir / "force.csv"
    _write_csv(
        force,
        ["subject_id", "modality", "session_id", "n_samples", "force_peak_n", "force_mean_on_n", "force_on_s",
         "force_psm1_on_s", "force_psm2_on_s", "force_impulse_ns", "n_recorded", "n_unknown", "states"],
        [[row.subject_id, modality, row.sessions[modality].id, f.n_samples, finite_or_none(f.peak_n),
          finite_or_none(f.mean_on_n), f.on_s, f.psm1_on_s, f.psm2_on_s, f.impulse_ns, f.n_recorded, f.n_unknown,
          " ".join(f"{k}={v}" for k, v in f.states.items())]
         for row in results.subjects for modality in MODALITIES
         if (f := row.forces.get(modality)) is not None and modality in row.sessions],
    )
    sus = out_dir / "sus.csv"
    extra = [m for m in results.modalities.get(SUS_KEY, []) if m not in PAPER_PAIR]
    _write_csv(
        sus,
        ["subject_id", "control", "ar", "paired", *extra],
        [[r.subject_id, r.sus.get("control"), r.sus.get("ar"), r.sus_paired, *(r.sus.get(m) for m in extra)]
         for r in results.subjects if r.sus],
    )
    return [summary, comparisons, per_subject, force, sus]


def report_markdown(results: StudyResults) -> str:
    t = results.thresholds
    n_paired = sum(r.paired for r in results.subjects)
    round_txt = "the last round of each subject and modality" if results.round == "last" else f"round {results.round}"
    lines = [
        "# SafeAR user study report",
        "",
        f"Generated {results.generated_at} from {results.database}. Analysed: {round_txt}.",
        f"Subjects: {len(results.subjects)}, with both modalities: {n_paired}. "
        f"Risk area {t['risk_m'] * 100:g} cm; a collision is a distance under {t['collision_threshold_m'] * 100:g} cm "
        f"lasting at least {t['collision_min_s']:g} s (counted once per episode and instrument).",
        "",
        "## Average values and p values (paper's Table V)",
        "",
        "Means over the subjects that did both modalities; p: two-sided Wilcoxon signed-rank test (paired, "
        f"scipy.stats.wilcoxon, zero_method=\"{ZERO_METHOD}\": pairs with a zero difference are dropped, so the "
        "test's effective n can be smaller than n). Distances are what the subjects could see: samples whose "
        "gauge showed NO DATA are excluded (counted per subject below).",
        "",
        "| Metric | Control | AR (Experiment) | P value | Significance | n (effective n, if smaller) |",
        "|---|---:|---:|---:|:---:|---:|",
    ]
    warnings = []
    for r in results.table():
        label = f"{r['label']} ({r['unit']})" if r["unit"] else r["label"]
        p = "–" if r["p_value"] is None else _fmt_p(r["p_value"])
        stars = r["stars"].replace("*", "\\*")
        lines.append(
            f"| {label} | {_fmt(r['control_mean'], r['decimals'])} | {_fmt(r['ar_mean'], r['decimals'])} | {p} | {stars} "
            f"| {_n_cell(r)} |"
        )
        if r["warning"]:
            warnings.append(f"- **{r['label']}**: {r['warning']}.")
    if warnings:
        lines += ["", "Warnings (small samples):", "", *warnings]
    lines += ["", f"Significance: {STARS_LEGEND}."]
    if results.beyond_paper:
        lines += _comparisons_markdown(results)
    lines += [
        "",
        "## Figures",
        "",
        "Box plots of the five metrics (one line per subject joins its two sessions; triangle: mean):",
        "",
        "![User study results](user_results.png)",
        "",
        "Per metric: " + ", ".join(f"[{m.symbol}](box_{m.key}.png) ([svg](box_{m.key}.svg))" for m in METRICS)
        + "; all figures also as SVG ([user_results.svg](user_results.svg)).",
        "",
        "SUS scores:",
        "",
        "![SUS scores](sus.png)",
        "",
        *(["All modalities (Holm-significant pairs bracketed):", "", "![All modalities](modalities.png)", ""]
          if results.beyond_paper else []),
        "## Per subject",
        "",
        "| Subject | Modality | Session | Round | " + " | ".join(
            f"{m.symbol} ({m.unit})" if m.unit else m.symbol for m in METRICS
        ) + " | SUS | NO DATA (PSM1 / PSM2 of samples) |",
        "|---|---|---:|---:|" + "---:|" * len(METRICS) + "---:|---:|",
    ]
    for row in results.subjects:
        for modality in MODALITIES:
            s, m = row.sessions.get(modality), row.metrics.get(modality)
            if s is None and modality not in row.sus:
                continue
            cells = [
                _fmt(finite_or_none(float(getattr(m, spec.attr)) * spec.scale), spec.decimals) if m else "–" for spec in METRICS
            ]
            sus = row.sus.get(modality)
            no_data = f"{m.no_data_psm1} / {m.no_data_psm2} of {m.n_samples}" if m else "–"
            lines.append(
                f"| {row.subject_id} | {MODALITY_LABEL[modality]} | {s.id if s else '–'} | {s.round if s else '–'} | "
                + " | ".join(cells) + f" | {_fmt(sus, 1)} | {no_data} |"
            )
    lines += _force_markdown(results)
    if results.excluded:
        lines += ["", "## Not in the paired analysis", ""] + [f"- {e}" for e in results.excluded]
    lines += [
        "",
        "## Files",
        "",
        "- `summary.csv`: the table above with standard deviations and the Wilcoxon statistic.",
        "- `comparisons.csv`: every pair of the modalities run, per metric, with the Holm-adjusted p.",
        "- `subjects.csv`: per subject and modality (metrics in cm / s, SUS).",
        "- `force.csv`: the commanded force per subject and modality (N, s, N s).",
        "- `sus.csv`: SUS score per subject and modality.",
        "- `user_results.{png,svg}`, `box_<metric>.{png,svg}`, `sus.{png,svg}`: the figures.",
        "",
    ]
    return "\n".join(lines)


def _force_markdown(results: StudyResults) -> list[str]:
    """What the subjects felt: the commanded force per modality (server/study/force.py)."""
    rows = results.force_table()
    if not any(r["recorded_sessions"] for r in rows):
        return ["", "## Force feedback", "", "No analysed session has a force record (sessions recorded before "
                "migration 0005, or by remote clients that send none)."]
    lines = [
        "", "## Force feedback (what the subjects felt)", "",
        "The wrench the console commanded to each master per frame (docs/haptics.md), per analysed session, "
        "averaged over the sessions of each modality: peak force, mean force while the fixture pushed, time with "
        "force on (either master; each sample holds until the next, at most the watchdog), impulse (both masters). "
        "Control and AR record zero force (\"disabled\").", "",
        "| Modality | Sessions (with a force record) | Peak (N) | Mean while on (N) | Time on (s) | Impulse (N s) "
        "| Records without a known force |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {MODALITY_LABEL[r['modality']]} | {r['sessions']} ({r['recorded_sessions']}) | "
                     f"{_fmt(r['peak_n'], 3)} | {_fmt(r['mean_on_n'], 3)} | {_fmt(r['on_s'], 2)} | "
                     f"{_fmt(r['impulse_ns'], 3)} | {r['unknown_records']} |")
    return lines


def _comparisons_markdown(results: StudyResults) -> list[str]:
    mods = ", ".join(LABELS[m] for m in results.modalities_run)
    lines = [
        "",
        "## All modalities: pairwise comparisons",
        "",
        f"Modalities run: {mods}. For each metric, every pair of the modalities with data: two-sided Wilcoxon "
        f"signed-rank test over the subjects who did both (zero_method=\"{ZERO_METHOD}\"), p adjusted with Holm's "
        "step-down method over that metric's pairs (statsmodels multipletests, method=\"holm\"; family size in the "
        "last column). Significance from the adjusted p. Means are over the subjects of each pair.",
        "",
        "| Metric | A | B | Mean A | Mean B | p | p (Holm) | Significance (Holm) | n (effective n) | family |",
        "|---|---|---|---:|---:|---:|---:|:---:|---:|---:|",
    ]
    for r in results.comparison_rows():
        label = f"{r['label']} ({r['unit']})" if r["unit"] else r["label"]
        lines.append(
            f"| {label} | {r['label_a']} | {r['label_b']} | {r['text']['a']} | {r['text']['b']} | {r['text']['p']} | "
            f"{r['text']['p_holm']} | {r['stars_holm'].replace('*', chr(92) + '*')} | {_n_cell(r)} | {r['family_size']} |"
        )
    if results.omnibus:
        lines += ["", "Friedman test over the subjects who did every modality run:", "",
                  "| Metric | Modalities | n | χ² | p | Significance |", "|---|---|---:|---:|---:|:---:|"]
        for key, label, unit, _ in _keys():
            o = results.omnibus.get(key)
            if o is None:
                continue
            p = "–" if not math.isfinite(o.p_value) else _fmt_p(o.p_value)
            chi = "–" if not math.isfinite(o.statistic) else f"{o.statistic:.2f}"
            lines.append(f"| {label} | {', '.join(LABELS[m] for m in o.modalities)} | {o.n} | {chi} | {p} | "
                         f"{o.stars.replace('*', chr(92) + '*')} |")
    warned = [r for r in results.comparison_rows() if r["warning"]]
    if warned:
        lines += ["", f"{len(warned)} of the {len(results.comparison_rows())} pairwise tests have too few subjects "
                  "for p < 0.05 (see comparisons.csv, column warning)."]
    return lines


def write_report(
    store: StudyStore,
    out_dir: str | Path,
    cfg: Any = None,
    *,
    round: RoundChoice = "last",
    progress: bool = True,
) -> Path:
    """Write ``report.md``, the figures (PNG and SVG) and the CSV files into ``out_dir``; returns report.md.

    Args:
        cfg: ``SafeARConfig`` or ``StudyConfig`` (thresholds); None for the defaults.
        round: ``"last"`` (default, as the paper) or a round number.
        progress: show a tqdm progress bar (stderr).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = analyse_study(store, cfg, round=round, progress=progress)
    write_csvs(results, out)
    for name in tqdm(PLOT_NAMES, desc="figures", unit="figure", disable=not progress):
        fig = make_figure(results, name)
        for fmt in ("png", "svg"):
            (out / f"{name}.{fmt}").write_bytes(figure_bytes(fig, fmt))
    report = out / "report.md"
    report.write_text(report_markdown(results), encoding="utf-8")
    return report
