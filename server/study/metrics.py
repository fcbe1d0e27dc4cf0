"""The user study's five performance metrics (the paper's Eqs. for D_min, D_mean, N_c, S_p, T_exe).

Plain functions over arrays, then ``SessionMetricsAccumulator`` (update / aggregate / reset) for streaming the
same computation over chunks of samples. No storage here: ``StudyStore.session_arrays`` gives the arrays.

Units: metres and seconds in and out. "Left" is PSM2 and "right" is PSM1, as in the paper; the metrics treat
the two instruments symmetrically, so the order of the arguments does not matter.

What the subject could see: the metrics are computed over the distances the console DISPLAYED. A sample
whose gauge showed NO DATA - the distance was unknown (NaN), or its inputs were missing, corrupt or stale
(``server.sessions.no_data_flags``: the rule the console's ``engine.instrument_json`` applies) - is excluded
from D_min, D_mean and N_c and counted (``SessionMetrics.no_data_psm1`` / ``no_data_psm2``). The caller passes
the ``psm1_shown`` / ``psm2_shown`` masks (``report.session_metrics_for`` derives them from the stored status
flags with ``server.sessions.shown_mask``); without them every known distance counts as shown.

Timeline segments: a session's samples may form several segments (a source switch starts a new one; a
stored backwards step in time is also a boundary, for data written before that rule). N_c and S_p are
computed within each segment (an episode or a path never joins two segments), T_exe is the sum of the
segments' spans, D_min and D_mean pool every segment. ``n_segments`` and ``n_clock_steps`` say what was found.

Unknown values: a distance of NaN means the pipeline did not know it (NO DATA on the gauge).
- ``d_min`` and ``d_mean`` ignore NaN samples (NaN only when no sample is known).
- In ``collision_count`` a NaN sample BREAKS an episode: contact must be *observed* for the whole second.
- ``path_length`` skips unknown tip positions and joins the known ones in order.

The one-second rule (``collision_count``), precisely:
    A sample is *in contact* when its distance is known and ``d < threshold_m`` (strictly, as the paper's
    "smaller than r"). An *episode* is a maximal run of consecutive in-contact samples; any other sample
    (``d >= threshold_m`` or NaN) ends it. Each sample holds until the next one, so an episode that starts at
    sample ``i`` and is ended by sample ``j`` lasts ``t[j] - t[i]``; an episode still running at the last
    sample lasts ``t[-1] - t[i] + (t[-1] - t[-2])`` (one more sample period). An episode counts as ONE
    collision when it lasts at least ``min_duration_s`` (with a 1e-9 s tolerance for float time stamps).
    At 30 Hz: 30 consecutive in-contact samples last exactly 1 s and count; 29 last 0.967 s and do not.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

TIME_TOLERANCE_S = 1e-9
"""Slack on the one-second rule so that 30 samples stamped k/30 s count as one second."""


def _distances(d: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(d, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be (N,) distances in m, got shape {arr.shape}")
    return arr


def _times(t: np.ndarray, n: int | None = None) -> np.ndarray:
    arr = np.asarray(t, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"t must be (N,) times in s, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"t has {arr.shape[0]} samples but the distances have {n}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("t must be finite")
    if arr.shape[0] > 1 and np.any(np.diff(arr) < 0):
        raise ValueError("t must be non-decreasing (samples in time order)")
    return arr


def _known(*arrays: np.ndarray) -> np.ndarray:
    parts = [a[np.isfinite(a)] for a in arrays]
    return np.concatenate(parts) if parts else np.empty(0)


def d_min(*distances: np.ndarray) -> float:
    """D_min: the smallest known distance of any instrument in any frame, m; NaN if none is known.

    Args:
        *distances: one (N,) array of per-frame distances in m per instrument (PSM2 = left, PSM1 = right).
    """
    known = _known(*(_distances(d, f"distances[{k}]") for k, d in enumerate(distances)))
    return float(known.min()) if known.size else float("nan")


def d_mean(*distances: np.ndarray, risk_m: float = 0.03) -> float:
    """D_mean: the mean of all known distances below ``risk_m`` (both instruments pooled), m.

    NaN when no instrument ever entered the risk area (no sample ``d < risk_m``).
    """
    known = _known(*(_distances(d, f"distances[{k}]") for k, d in enumerate(distances)))
    inside = known[known < risk_m]
    return float(inside.mean()) if inside.size else float("nan")


def collision_episodes(
    t: np.ndarray, d: np.ndarray, *, threshold_m: float = 0.005
) -> list[tuple[int, int, float]]:
    """Every contact episode of ONE instrument as ``(first_index, last_index, duration_s)``.

    See the module docstring for the definition of an episode and its duration.
    """
    d = _distances(d, "d")
    t = _times(t, d.shape[0])
    contact = np.isfinite(d) & (d < threshold_m)
    if not contact.any():
        return []
    edges = np.diff(np.concatenate([[0], contact.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)  # index of the first sample after the run
    n = d.shape[0]
    tail_period = float(t[-1] - t[-2]) if n > 1 else 0.0
    out = []
    for i, j in zip(starts, ends):
        end_t = t[j] if j < n else t[-1] + tail_period
        out.append((int(i), int(j - 1), float(end_t - t[i])))
    return out


def collision_count(
    t: np.ndarray, d: np.ndarray, *, threshold_m: float = 0.005, min_duration_s: float = 1.0
) -> int:
    """Collisions of ONE instrument: contact episodes (``d < threshold_m``) lasting ``>= min_duration_s``.

    An episode counts once however long it lasts; NaN ends an episode.

    Args:
        t: (N,) s, sample times in order.
        d: (N,) m, that instrument's distance per sample (NaN unknown).
    """
    return sum(
        1
        for _, _, duration in collision_episodes(t, d, threshold_m=threshold_m)
        if duration >= min_duration_s - TIME_TOLERANCE_S
    )


def n_collisions(
    t: np.ndarray,
    *distances: np.ndarray,
    threshold_m: float = 0.005,
    min_duration_s: float = 1.0,
) -> int:
    """N_c: ``collision_count`` per instrument, summed over the instruments."""
    return sum(
        collision_count(t, d, threshold_m=threshold_m, min_duration_s=min_duration_s) for d in distances
    )


def _tips(p: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) tip positions in m, got shape {arr.shape}")
    return arr


def path_length(*tips: np.ndarray) -> float:
    """S_p: the summed path length of every instrument tip, m.

    Args:
        *tips: one (N, 3) array of tip positions in m (ecm) per instrument; rows with any NaN are skipped,
            so a gap is bridged by the straight segment between the known positions around it.
    """
    total = 0.0
    for k, p in enumerate(tips):
        arr = _tips(p, f"tips[{k}]")
        arr = arr[np.all(np.isfinite(arr), axis=1)]
        if arr.shape[0] > 1:
            total += float(np.linalg.norm(np.diff(arr, axis=0), axis=1).sum())
    return total


def execution_time(t: np.ndarray) -> float:
    """T_exe = T_end - T_start: the span of the session's sample times, s (0 for one sample, NaN for none).

    Pauses are logged as events but not subtracted (the paper's task has none).
    """
    t = _times(t)
    return float(t[-1] - t[0]) if t.size else float("nan")


@dataclass(frozen=True)
class SessionMetrics:
    """The five metrics of one session, in SI units (the report converts to cm)."""

    d_min_m: float
    d_mean_m: float
    n_collisions: int
    path_length_m: float
    execution_time_s: float
    n_samples: int = 0
    no_data_psm1: int = 0
    no_data_psm2: int = 0
    """Samples whose gauge showed NO DATA (excluded from D_min, D_mean, N_c), per instrument."""
    hidden_psm1: int = 0
    hidden_psm2: int = 0
    """Of those, samples with a computed distance the console did not show (stale or missing inputs)."""
    n_segments: int = 1
    """Timeline segments (source switches and backwards time steps split a session); 0 without samples."""
    n_clock_steps: int = 0
    """Backwards time steps found inside a stored segment (an anomaly: the metrics treat each as a boundary)."""

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def segment_bounds(t: np.ndarray, segment: np.ndarray | None = None) -> tuple[list[tuple[int, int]], int]:
    """Split samples (in sample order) into runs ``[start, stop)`` where ``segment`` is constant and ``t`` does
    not decrease; returns the runs and the number of backwards steps found inside a segment."""
    t = np.asarray(t, dtype=np.float64)
    n = t.shape[0]
    if n == 0:
        return [], 0
    seg = np.zeros(n, dtype=np.int64) if segment is None else np.asarray(segment, dtype=np.int64)
    if seg.shape != (n,):
        raise ValueError(f"segment must be (N,) = ({n},), got {seg.shape}")
    back = np.diff(t) < 0
    switch = np.diff(seg) != 0
    steps = int(np.count_nonzero(back & ~switch))
    cuts = np.flatnonzero(back | switch) + 1
    edges = [0, *cuts.tolist(), n]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:])], steps


def session_metrics(
    t: np.ndarray,
    psm1_distance_m: np.ndarray,
    psm2_distance_m: np.ndarray,
    psm1_tip_ecm: np.ndarray,
    psm2_tip_ecm: np.ndarray,
    *,
    risk_m: float = 0.03,
    collision_threshold_m: float = 0.005,
    collision_min_s: float = 1.0,
    psm1_shown: np.ndarray | None = None,
    psm2_shown: np.ndarray | None = None,
    segment: np.ndarray | None = None,
) -> SessionMetrics:
    """All five metrics of one session from its (N,) times, (N,) distances and (N, 3) tips.

    Args:
        psm1_shown, psm2_shown: (N,) bool, the console displayed that distance (module doc); None: all known.
        segment: (N,) int timeline segment per sample; None: one segment (backwards steps still split it).
    """
    d1 = _distances(psm1_distance_m, "psm1_distance_m").copy()
    d2 = _distances(psm2_distance_m, "psm2_distance_m").copy()
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] != d1.shape[0] or d2.shape[0] != d1.shape[0]:
        raise ValueError(f"t {t.shape}, psm1 {d1.shape} and psm2 {d2.shape} must be (N,) of one N")
    if not np.all(np.isfinite(t)):
        raise ValueError("t must be finite")
    counts = []
    for d, shown in ((d1, psm1_shown), (d2, psm2_shown)):
        known = np.isfinite(d)
        vis = known if shown is None else (np.asarray(shown, dtype=bool) & known)
        counts.append((int(np.count_nonzero(~vis)), int(np.count_nonzero(known & ~vis))))
        d[~vis] = np.nan
    tip1, tip2 = _tips(psm1_tip_ecm, "psm1_tip_ecm"), _tips(psm2_tip_ecm, "psm2_tip_ecm")
    runs, steps = segment_bounds(t, segment)
    n_c = sum(
        n_collisions(t[a:b], d1[a:b], d2[a:b], threshold_m=collision_threshold_m, min_duration_s=collision_min_s)
        for a, b in runs
    )
    s_p = sum(path_length(tip1[a:b], tip2[a:b]) for a, b in runs)
    t_exe = sum(execution_time(t[a:b]) for a, b in runs) if runs else float("nan")
    return SessionMetrics(
        d_min_m=d_min(d1, d2),
        d_mean_m=d_mean(d1, d2, risk_m=risk_m),
        n_collisions=int(n_c),
        path_length_m=float(s_p),
        execution_time_s=float(t_exe),
        n_samples=int(t.shape[0]),
        no_data_psm1=counts[0][0],
        no_data_psm2=counts[1][0],
        hidden_psm1=counts[0][1],
        hidden_psm2=counts[1][1],
        n_segments=len(runs),
        n_clock_steps=steps,
    )


class _EpisodeTracker:
    """Streaming form of ``collision_count`` for one instrument."""

    def __init__(self, threshold_m: float, min_duration_s: float) -> None:
        self.threshold_m = threshold_m
        self.min_duration_s = min_duration_s
        self.reset()

    def reset(self) -> None:
        self.count = 0
        self.start_t: float | None = None

    def _close(self, end_t: float) -> None:
        if self.start_t is not None and end_t - self.start_t >= self.min_duration_s - TIME_TOLERANCE_S:
            self.count += 1
        self.start_t = None

    def update(self, t: np.ndarray, d: np.ndarray) -> None:
        contact = np.isfinite(d) & (d < self.threshold_m)
        for ti, ci in zip(t.tolist(), contact.tolist()):
            if ci and self.start_t is None:
                self.start_t = ti
            elif not ci and self.start_t is not None:
                self._close(ti)

    def pending(self, last_t: float, tail_period: float) -> int:
        """Count including an episode still open at the last sample (not closed: more samples may come)."""
        if self.start_t is not None and last_t + tail_period - self.start_t >= self.min_duration_s - TIME_TOLERANCE_S:
            return self.count + 1
        return self.count


class SessionMetricsAccumulator:
    """Accumulates ``session_metrics`` over chunks of one session's samples (in time order).

    ``update`` takes the same arrays as ``session_metrics`` for the next chunk; ``aggregate`` returns the
    metrics of everything seen so far (equal to ``session_metrics`` on the concatenation); ``reset`` clears.
    It covers ONE timeline segment and takes the distances as displayed (NaN where the gauge showed NO DATA,
    e.g. ``np.where(shown, d, nan)``); ``session_metrics`` does both itself.
    """

    def __init__(self, *, risk_m: float = 0.03, collision_threshold_m: float = 0.005, collision_min_s: float = 1.0):
        self.risk_m = risk_m
        self._episodes = [_EpisodeTracker(collision_threshold_m, collision_min_s) for _ in range(2)]
        self.reset()

    def reset(self) -> None:
        self._min = float("inf")
        self._risk_sum = 0.0
        self._risk_n = 0
        self._path = 0.0
        self._last_tip: list[np.ndarray | None] = [None, None]
        self._first_t: float | None = None
        self._last_t: float | None = None
        self._prev_t: float | None = None
        self._n = 0
        for e in self._episodes:
            e.reset()

    def update(
        self,
        t: np.ndarray,
        psm1_distance_m: np.ndarray,
        psm2_distance_m: np.ndarray,
        psm1_tip_ecm: np.ndarray,
        psm2_tip_ecm: np.ndarray,
    ) -> None:
        d1 = _distances(psm1_distance_m, "psm1_distance_m")
        d2 = _distances(psm2_distance_m, "psm2_distance_m")
        t = _times(t, d1.shape[0])
        if d2.shape[0] != t.shape[0]:
            raise ValueError(f"psm2_distance_m has {d2.shape[0]} samples, t has {t.shape[0]}")
        if t.size == 0:
            return
        if self._last_t is not None and t[0] < self._last_t:
            raise ValueError("chunks must arrive in time order")
        known = _known(d1, d2)
        if known.size:
            self._min = min(self._min, float(known.min()))
            inside = known[known < self.risk_m]
            self._risk_sum += float(inside.sum())
            self._risk_n += int(inside.size)
        for k, (d, p) in enumerate(((d1, psm1_tip_ecm), (d2, psm2_tip_ecm))):
            self._episodes[k].update(t, d)
            arr = _tips(p, f"tip[{k}]")
            arr = arr[np.all(np.isfinite(arr), axis=1)]
            if arr.shape[0]:
                if self._last_tip[k] is not None:
                    arr = np.vstack([self._last_tip[k][None], arr])
                self._path += float(np.linalg.norm(np.diff(arr, axis=0), axis=1).sum())
                self._last_tip[k] = arr[-1].copy()
        if self._first_t is None:
            self._first_t = float(t[0])
        if t.size > 1:
            self._prev_t = float(t[-2])
        elif self._last_t is not None:
            self._prev_t = self._last_t
        self._last_t = float(t[-1])
        self._n += int(t.size)

    def aggregate(self) -> SessionMetrics:
        if self._n == 0:
            return SessionMetrics(float("nan"), float("nan"), 0, 0.0, float("nan"), 0, n_segments=0)
        tail = 0.0 if self._prev_t is None else self._last_t - self._prev_t
        return SessionMetrics(
            d_min_m=self._min if np.isfinite(self._min) else float("nan"),
            d_mean_m=self._risk_sum / self._risk_n if self._risk_n else float("nan"),
            n_collisions=sum(e.pending(self._last_t, tail) for e in self._episodes),
            path_length_m=self._path,
            execution_time_s=self._last_t - self._first_t,
            n_samples=self._n,
        )
