"""The stereo evaluation harness: every disparity method on every ``StereoSample``, scored as the paper's
Table I (depth, where known) plus the stereo-benchmark disparity metrics, with the time per frame.

Per frame and method (``pipeline/evaluation/metrics.py`` does the scoring):

- disparity: ``disparity_metrics`` over the sample's ``valid`` pixels: EPE (px, over pixels with an estimate),
  bad-1/2/3 (percent of *all* valid pixels, a missing estimate counted as wrong), density (fraction);
- depth (samples with depth truth and a calibration): the estimate converted with Z = f B / (d - doffs),
  ``depth_metrics`` over the valid pixels (MeAE, MAE, RMSE, Sq Rel in mm; Abs Rel; delta < 1.25^k; coverage),
  and the same inside the vessel mask where the sample has one (simulator);
- time: wall-clock ms of the estimator call alone (one untimed warm-up call per estimator first).

``summarise`` gives mean and std over frames (as the paper's Table I: mean +- std over the 16 SERV-CT pairs);
``format_table`` prints it.

Without ground truth (a lab's own recording), ``evaluate_without_truth`` measures per pair and method what
needs none (``no_truth_figures``): ``density``, ``mask_density`` (inside a region of interest such as the
vessel mask), ``photometric_l1`` (mean absolute grey-level difference between the left image and the right
image warped by the disparity, over the valid pixels; ``photometric_l1_unwarped`` is the same for the
unwarped right image over the same pixels: a map that explains the pair scores well below it) and
``ms_per_frame``; the search range is the runner's (``[disparity] range``, "auto": estimated per pair).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from pipeline.jsonsafe import finite_or_none
from pipeline.evaluation.metrics import DepthMetric, DisparityMetric, ScalarMetric
from pipeline.perception.disparity import DisparityConfig, DisparityEstimator, SearchRange
from pipeline.perception.disparity_methods import make_disparity
from pipeline.tools.stereo.datasets import StereoSample

CLASSICAL_METHODS = ("bm", "sgbm", "sgbm_wls")

EstimatorFactory = Callable[[str, int], DisparityEstimator]
"""(method name, search range px) -> a built estimator."""


def config_factory(base: DisparityConfig) -> EstimatorFactory:
    """Estimators from ``make_disparity`` with ``base``'s settings, the method and search range replaced."""

    def build(method: str, num_disparities: int) -> DisparityEstimator:
        return make_disparity(base.model_copy(update={"method": method, "num_disparities": int(num_disparities)}))

    return build


@dataclass
class MethodScores:
    """Accumulated per-frame scores of one method."""

    disparity: DisparityMetric = field(default_factory=DisparityMetric)
    depth: DepthMetric = field(default_factory=DepthMetric)
    vessel: DepthMetric = field(default_factory=DepthMetric)
    time: ScalarMetric = field(default_factory=ScalarMetric)


def score_frame(scores: MethodScores, sample: StereoSample, disparity_px: np.ndarray, ms: float) -> None:
    """Add one method's estimate on one sample to its accumulators."""
    d = np.asarray(disparity_px, np.float32)
    if d.shape != sample.gt_disparity.shape:
        raise ValueError(f"{sample.name}: estimate {d.shape} and truth {sample.gt_disparity.shape} differ in shape")
    scores.disparity.update(d, sample.gt_disparity, mask=sample.valid)
    scores.time.update({"ms": ms})
    if sample.has_depth:
        z = sample.depth_from_disparity(d)
        scores.depth.update(z, sample.gt_depth_m, mask=sample.valid)
        if sample.vessel_mask is not None:
            scores.vessel.update(z, sample.gt_depth_m, mask=sample.valid & sample.vessel_mask)


def evaluate(
    samples: Iterable[StereoSample],
    methods: Sequence[str],
    factory: EstimatorFactory,
    *,
    num_disparities: int | None = None,
    default_num_disparities: int = 64,
    total: int | None = None,
    repeat: int = 1,
    progress: bool = True,
) -> dict[str, MethodScores]:
    """Run and score every method on every sample.

    Args:
        samples: the pairs (consumed once; loaded lazily is fine).
        methods: method names ``factory`` knows.
        factory: builds an estimator per (method, search range); built once per distinct range.
        num_disparities: force this search range (px, multiple of 16) for every sample; None = the sample's
            suggestion (``StereoSample.num_disparities``), else ``default_num_disparities``.
        total: number of samples, for the progress bar.
        repeat: run each estimator this many times per sample; its time is the median (its last output is
            scored). More than 1 steadies the timing of a single pair.
        progress: tqdm bar on stderr.
    Returns:
        method -> its ``MethodScores``.
    """
    from tqdm import tqdm

    if not methods:
        raise ValueError("no stereo method to evaluate")
    scores = {m: MethodScores() for m in methods}
    built: dict[tuple[str, int], DisparityEstimator] = {}
    bar = tqdm(total=total, disable=not progress, desc="stereo eval", unit="pair")
    try:
        for sample in samples:
            nd = int(num_disparities or sample.num_disparities or default_num_disparities)
            for m in methods:
                bar.set_postfix_str(f"{sample.name} {m}", refresh=False)
                key = (m, nd)
                if key not in built:
                    built[key] = factory(m, nd)
                    built[key](sample.left, sample.right)  # warm-up: allocations, lazy initialisation
                est = built[key]
                times = []
                for _ in range(max(1, int(repeat))):
                    t0 = time.perf_counter()
                    d = est(sample.left, sample.right)
                    times.append((time.perf_counter() - t0) * 1e3)
                ms = float(np.median(times))
                score_frame(scores[m], sample, d, ms)
            bar.update(1)
    finally:
        bar.close()
    return scores


# ----------------------------------------------------------------------------------------------- summary
_DISP = (("epe_px", "epe_px"), ("bad1_all", "bad_1"), ("bad2_all", "bad_2"), ("bad3_all", "bad_3"),
         ("density", "density"))
_DEPTH = (("meae_mm", "meae_mm"), ("mae_mm", "mae_mm"), ("rmse_mm", "rmse_mm"), ("abs_rel", "abs_rel"),
          ("sq_rel_mm", "sq_rel_mm"), ("delta_1", "delta_1"), ("delta_2", "delta_2"), ("delta_3", "delta_3"),
          ("depth_coverage", "coverage"))


def summarise(scores: Mapping[str, MethodScores]) -> dict[str, dict]:
    """method -> figures, means over frames: ``epe_px``, ``bad1_all``/``bad2_all``/``bad3_all`` (percent),
    ``density`` (fraction), ``ms_per_frame``, ``frames``; with depth ``meae_mm``, ``mae_mm``, ``rmse_mm``,
    ``abs_rel``, ``sq_rel_mm``, ``delta_1..3``, ``depth_coverage``; with a vessel mask the same prefixed
    ``vessel_``; and ``std``: the same keys' standard deviations over frames. NaN -> None (JSON null)."""
    out: dict[str, dict] = {}
    for m, s in scores.items():
        row: dict = {}
        std: dict = {}
        agg = s.disparity.aggregate()
        for key, src in _DISP:
            row[key], std[key] = finite_or_none(agg[src]["mean"]), finite_or_none(agg[src]["std"])
        t = s.time.aggregate().get("ms", {"mean": float("nan"), "std": float("nan")})
        row["ms_per_frame"], std["ms_per_frame"] = finite_or_none(t["mean"]), finite_or_none(t["std"])
        row["frames"] = s.disparity.frames
        for prefix, acc in (("", s.depth), ("vessel_", s.vessel)):
            if not acc.frames:
                continue
            agg = acc.aggregate()
            for key, src in _DEPTH:
                row[prefix + key], std[prefix + key] = finite_or_none(agg[src]["mean"]), finite_or_none(agg[src]["std"])
        row["std"] = std
        out[m] = row
    return out


TABLE_COLUMNS = (
    ("MeAE (mm)", "meae_mm", 2), ("MAE (mm)", "mae_mm", 2), ("RMSE (mm)", "rmse_mm", 2),
    ("Abs Rel", "abs_rel", 3), ("Sq Rel", "sq_rel_mm", 2), ("d<1.25", "delta_1", 2), ("d<1.25^2", "delta_2", 2),
    ("d<1.25^3", "delta_3", 2), ("EPE (px)", "epe_px", 2), ("bad-1 %", "bad1_all", 1), ("bad-2 %", "bad2_all", 1),
    ("bad-3 %", "bad3_all", 1), ("density", "density", 3), ("ms/frame", "ms_per_frame", 1),
)


def _cell(row: dict, key: str, digits: int, with_std: bool) -> str:
    v = row.get(key)
    if v is None:
        return "-"
    s = row.get("std", {}).get(key)
    if with_std and s is not None and row.get("frames", 0) > 1:
        return f"{v:.{digits}f}±{s:.{digits}f}"
    return f"{v:.{digits}f}"


def format_table(summary: Mapping[str, dict], *, title: str = "", vessel: bool = True) -> str:
    """The paper's Table I layout (depth columns, then the disparity ones and ms/frame), mean±std over frames;
    depth columns are dropped when no method has depth figures; a second block for the vessel region."""
    has_depth = any(r.get("mae_mm") is not None for r in summary.values())
    cols = [c for c in TABLE_COLUMNS if has_depth or not c[1].endswith(("_mm", "abs_rel")) and
            not c[1].startswith("delta")]
    with_std = any(r.get("frames", 0) > 1 for r in summary.values())
    lines = []
    if title:
        lines.append(title)
    lines += _block(summary, cols, with_std, "Method")
    if vessel and any(r.get("vessel_mae_mm") is not None for r in summary.values()):
        vcols = [(f"vessel {h}", "vessel_" + k, d) for h, k, d in TABLE_COLUMNS[:8]]
        lines += ["", "Vessel region (simulator vessel mask):"]
        lines += _block(summary, vcols, with_std, "Method")
    return "\n".join(lines)


def _block(summary: Mapping[str, dict], cols, with_std: bool, first: str) -> list[str]:
    header = [first] + [h for h, _, _ in cols]
    rows = [[m] + [_cell(r, k, d, with_std) for _, k, d in cols] for m, r in summary.items()]
    widths = [max(len(str(x[i])) for x in [header] + rows) for i in range(len(header))]
    fmt = lambda cells: "  ".join(str(c).rjust(w) if i else str(c).ljust(w)  # noqa: E731
                                  for i, (c, w) in enumerate(zip(cells, widths)))
    return [fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows]


# ------------------------------------------------------------------------------------ without ground truth
def photometric_l1(left_grey: np.ndarray, right_grey: np.ndarray, disparity_px: np.ndarray) -> tuple[float, float, int]:
    """How well a disparity map explains the pair, without truth.

    The right image is warped onto the left one by the disparity (left pixel (u, v) takes the right image at
    (u - d, v), bilinear) and compared with the left image.

    Args:
        left_grey, right_grey: (h, w) uint8 rectified grey images.
        disparity_px: (h, w) float px, NaN invalid.
    Returns:
        (warped L1, unwarped L1, pixels): mean absolute grey-level difference (0..255) between the left image
        and the warped right image over the valid pixels (finite disparity, ``u - d`` inside the right image),
        the same for the unwarped right image over the same pixels (the reference a useless map scores), and
        the number of those pixels. NaN, NaN, 0 when there are none.
    """
    d = np.asarray(disparity_px, np.float32)
    h, w = d.shape
    if left_grey.shape != (h, w) or right_grey.shape != (h, w):
        raise ValueError(f"photometric_l1: images {left_grey.shape}/{right_grey.shape} and disparity {d.shape} differ")
    u = np.arange(w, dtype=np.float32)[None, :] - d
    valid = np.isfinite(u) & (u >= 0) & (u <= w - 1)
    n = int(valid.sum())
    if n == 0:
        return float("nan"), float("nan"), 0
    map_x = np.where(valid, u, np.float32(-1)).astype(np.float32)
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).astype(np.float32)
    import cv2

    warped = cv2.remap(right_grey, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    L = left_grey.astype(np.float32)
    l1 = float(np.abs(L - warped.astype(np.float32))[valid].mean())
    l1_unwarped = float(np.abs(L - right_grey.astype(np.float32))[valid].mean())
    return l1, l1_unwarped, n


def no_truth_figures(left: np.ndarray, right: np.ndarray, disparity_px: np.ndarray,
                     mask: np.ndarray | None = None) -> dict[str, float]:
    """The figures that need no ground truth, for one estimate on one pair.

    Args:
        left, right: (h, w, 3) uint8 BGR (or (h, w) grey) rectified pair.
        disparity_px: (h, w) float32 px, NaN invalid.
        mask: optional (h, w) bool region of interest (the vessel).
    Returns:
        ``density`` (fraction of pixels with a disparity), ``mask_density`` (the same inside ``mask``; NaN
        without one or for an empty mask), ``photometric_l1`` and ``photometric_l1_unwarped``
        (``photometric_l1``, grey levels), ``mask_photometric_l1`` (warped L1 inside the mask).
    """
    import cv2

    grey = [im if im.ndim == 2 else cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (left, right)]
    d = np.asarray(disparity_px, np.float32)
    ok = np.isfinite(d)
    l1, l1_ref, _ = photometric_l1(grey[0], grey[1], d)
    out = {"density": float(ok.mean()), "mask_density": float("nan"), "photometric_l1": l1,
           "photometric_l1_unwarped": l1_ref, "mask_photometric_l1": float("nan")}
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != d.shape:
            raise ValueError(f"mask {m.shape} and disparity {d.shape} differ in shape")
        if m.any():
            out["mask_density"] = float(ok[m].mean())
            out["mask_photometric_l1"] = photometric_l1(grey[0], grey[1], np.where(m, d, np.nan))[0]
    return out


@dataclass
class PairSample:
    """A rectified pair without ground truth (``safear stereo eval --left/--right`` or ``--source``)."""

    name: str
    left: np.ndarray
    right: np.ndarray
    """(h, w, 3) uint8 BGR rectified pair."""
    mask: np.ndarray | None = None
    """(h, w) bool region of interest (``mask_density``), or None."""
    doffs_px: float | None = None
    """cx_right - cx_left, px, when a calibration is known (clamps the estimated search range)."""


RangeFactory = Callable[[str, SearchRange], DisparityEstimator]
"""(method name, search range) -> a built estimator."""

NO_TRUTH_KEYS = ("density", "mask_density", "photometric_l1", "photometric_l1_unwarped", "mask_photometric_l1",
                 "ms_per_frame")


def evaluate_without_truth(
    samples: Iterable[PairSample],
    methods: Sequence[str],
    factory: RangeFactory,
    cfg: DisparityConfig,
    *,
    search: SearchRange | None = None,
    total: int | None = None,
    repeat: int = 1,
    progress: bool = True,
) -> list[dict]:
    """Run every method on every pair and measure what needs no truth (``no_truth_figures``, time).

    Args:
        samples: the pairs.
        methods: method names ``factory`` knows.
        factory: builds an estimator per (method, search range); built once per distinct range.
        cfg: the ``[disparity]`` settings: its ``range`` ("tight" / "auto": ``estimate_search_range`` per
            pair, as the runner does at start; with a mask and ``range_guard``, then the runner's guard on a
            steady scene: estimated again, wider, while ``check_search_range`` asks, and the at-limit mask
            pixels dropped from every method's map) and fixed range.
        search: force this search range for every pair (None: from ``cfg``).
        repeat: time each call this many times (median).
    Returns:
        One row per pair: ``{"pair", "search": {min_disparity, num_disparities, source, matches, widened,
        measured},
        "range_ms", "methods": {method: figures + ms_per_frame}}``.
    """
    from tqdm import tqdm

    from pipeline.perception.disparity import check_search_range, estimate_search_range, widen_search_range

    if not methods:
        raise ValueError("no stereo method to evaluate")
    built: dict[tuple, DisparityEstimator] = {}
    rows: list[dict] = []

    def estimator(m: str, sr: SearchRange, s: PairSample) -> DisparityEstimator:
        key = (m, sr.min_disparity, sr.num_disparities)
        if key not in built:
            built[key] = factory(m, sr)
            built[key](s.left, s.right)  # warm-up
        return built[key]

    bar = tqdm(total=total, disable=not progress, desc="stereo eval", unit="pair")
    try:
        for s in samples:
            t0 = time.perf_counter()
            sr = search if search is not None else estimate_search_range(s.left, s.right, cfg, doffs_px=s.doffs_px)
            range_ms = (time.perf_counter() - t0) * 1e3
            guard = search is None and cfg.range != "fixed" and cfg.range_guard and s.mask is not None
            while guard:  # the runner's guard on a steady scene (bounded: each retry widens, at most a few)
                _, check = check_search_range(estimator(methods[0], sr, s)(s.left, s.right), s.mask, sr, cfg,
                                              doffs_px=s.doffs_px)
                if not check.retry:
                    break
                sr = widen_search_range(estimate_search_range(s.left, s.right, cfg, doffs_px=s.doffs_px), sr, check,
                                        cfg, doffs_px=s.doffs_px)
            row = {"pair": s.name, "range_ms": range_ms, "methods": {},
                   "search": {"min_disparity": sr.min_disparity, "num_disparities": sr.num_disparities,
                              "source": sr.source, "matches": sr.matches, "widened": sr.widened,
                              "measured": None if sr.measured is None else list(sr.measured)}}
            for m in methods:
                bar.set_postfix_str(f"{s.name} {m}", refresh=False)
                est = estimator(m, sr, s)
                times = []
                for _ in range(max(1, int(repeat))):
                    t0 = time.perf_counter()
                    d = est(s.left, s.right)
                    times.append((time.perf_counter() - t0) * 1e3)
                if guard:  # what the runner reprojects: the at-limit mask pixels dropped
                    d, _ = check_search_range(d, s.mask, sr, cfg, doffs_px=s.doffs_px)
                fig = no_truth_figures(s.left, s.right, d, s.mask)
                fig["ms_per_frame"] = float(np.median(times))
                row["methods"][m] = fig
            rows.append(row)
            bar.update(1)
    finally:
        bar.close()
    return rows


def summarise_without_truth(rows: Sequence[dict]) -> dict[str, dict]:
    """method -> mean of each ``NO_TRUTH_KEYS`` figure over pairs (NaN-aware; None when never measured), plus
    ``mask_density_min`` (the worst pair) and ``frames``."""
    out: dict[str, dict] = {}
    methods = list(dict.fromkeys(m for r in rows for m in r["methods"]))
    for m in methods:
        figs = [r["methods"][m] for r in rows if m in r["methods"]]
        row: dict = {"frames": len(figs)}
        for k in NO_TRUTH_KEYS:
            v = np.array([f[k] for f in figs], np.float64)
            row[k] = finite_or_none(float(np.nanmean(v))) if np.isfinite(v).any() else None
        md = np.array([f["mask_density"] for f in figs], np.float64)
        row["mask_density_min"] = finite_or_none(float(np.nanmin(md))) if np.isfinite(md).any() else None
        out[m] = row
    return out


def format_no_truth(rows: Sequence[dict], summary: Mapping[str, dict], *, title: str = "") -> str:
    """Per-pair rows (when there are several) and the per-method summary as text tables."""
    def num(v, digits):
        return "-" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"

    lines = [title] if title else []
    header = ["pair", "method", "search px", "density", "mask_density", "photometric_l1", "l1_unwarped", "ms"]
    body = []
    if len(rows) > 1:
        for r in rows:
            sr = r["search"]
            rng = f"{sr['min_disparity']}..{sr['min_disparity'] + sr['num_disparities'] - 1}"
            for m, f in r["methods"].items():
                body.append([r["pair"], m, rng, num(f["density"], 3), num(f["mask_density"], 3),
                             num(f["photometric_l1"], 2), num(f["photometric_l1_unwarped"], 2),
                             num(f["ms_per_frame"], 1)])
    elif rows:
        sr = rows[0]["search"]
        lines.append(f"search range {sr['min_disparity']}..{sr['min_disparity'] + sr['num_disparities'] - 1} px "
                     f"({sr['source']}" + (f"; {sr['matches']} matches span {sr['measured'][0]:.1f}.."
                                           f"{sr['measured'][1]:.1f} px)" if sr["measured"] else ")"))
    if body:
        lines += _text_table(header, body) + [""]
    sh = ["method", "pairs", "density", "mask_density", "mask_density_min", "photometric_l1", "l1_unwarped",
          "ms_per_frame"]
    sb = [[m, str(s["frames"]), num(s["density"], 3), num(s["mask_density"], 3), num(s["mask_density_min"], 3),
           num(s["photometric_l1"], 2), num(s["photometric_l1_unwarped"], 2), num(s["ms_per_frame"], 1)]
          for m, s in summary.items()]
    lines += (["Summary (mean over pairs):"] if body else []) + _text_table(sh, sb)
    return "\n".join(lines)


def _text_table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(str(x[i])) for x in [header] + rows) for i in range(len(header))]
    fmt = lambda cells: "  ".join(str(c).rjust(w) if i else str(c).ljust(w)  # noqa: E731
                                  for i, (c, w) in enumerate(zip(cells, widths)))
    return [fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows]
