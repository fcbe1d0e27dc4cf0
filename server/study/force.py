"""What the surgeon felt: the virtual fixture's commanded force per session (docs/haptics.md, docs/study.md).

From the per-sample record (``samples.psm{1,2}_force_n`` / ``_force_state``, migration 0005), per session:

- ``peak_n``: the largest force commanded to either master, N;
- ``mean_on_n``: the mean force while the fixture pushed (samples with state "active", both masters pooled), N;
- ``on_s``: the time either master was pushed, s; ``psm1_on_s`` / ``psm2_on_s`` per master;
- ``impulse_ns``: the force integrated over time, both masters summed, N s;
- ``states``: how many (master, sample) records had each state ("active", "stale", "disabled", ...).

Time, precisely: each sample's force holds until the next sample of its timeline segment (the publisher
re-sends the newest force until a new frame comes), the last sample of a segment for one more sample period,
and never longer than the watchdog (``[haptics] watchdog_s``): after that the publisher sends zero whatever the
record says (a stall has no frames, so no samples; the console logs a ``haptics_watchdog`` event). At 30 Hz, 30
consecutive active samples are 1 s of force on.

Unknown: a sample without a force record (NULL: rows from before migration 0005, remote clients that send
none) or with an unknown vector ("disconnected") counts in ``n_unknown`` and adds nothing; all-unknown
sessions give NaN peak and mean, 0 s on. Pure numpy over ``StudyStore.force_arrays``; SI units.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.study.metrics import segment_bounds

DEFAULT_WATCHDOG_S = 0.15
"""``[haptics] watchdog_s``'s default, used when neither the session's config snapshot nor the config has one."""


@dataclass(frozen=True)
class ForceSummary:
    """One session's commanded force (module doc). N, s."""

    n_samples: int
    n_recorded: int
    """(master, sample) records with a known force (at most 2 x n_samples)."""
    n_unknown: int
    """(master, sample) records without a known force (not recorded, or "disconnected")."""
    peak_n: float
    mean_on_n: float
    on_s: float
    psm1_on_s: float
    psm2_on_s: float
    impulse_ns: float
    states: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in ("n_samples", "n_recorded", "n_unknown", "peak_n", "mean_on_n", "on_s",
                                             "psm1_on_s", "psm2_on_s", "impulse_ns")}
        out["states"] = dict(self.states)
        return out


def hold_times(t: np.ndarray, segment: np.ndarray | None = None, *, cap_s: float = DEFAULT_WATCHDOG_S) -> np.ndarray:
    """(N,) s each sample's value holds: until the next sample of its segment; the last of a segment one more
    sample period (0 when alone); at most ``cap_s``."""
    t = np.asarray(t, dtype=np.float64)
    out = np.zeros(t.shape[0])
    runs, _ = segment_bounds(t, segment)
    for a, b in runs:
        if b - a > 1:
            dt = np.diff(t[a:b])
            out[a:b - 1] = dt
            out[b - 1] = dt[-1]
    return np.minimum(out, float(cap_s))


def force_summary(t: np.ndarray, psm1_force_n: np.ndarray, psm2_force_n: np.ndarray, psm1_state: np.ndarray,
                  psm2_state: np.ndarray, *, segment: np.ndarray | None = None,
                  watchdog_s: float = DEFAULT_WATCHDOG_S) -> ForceSummary:
    """The summary of (N,) samples: times (s), force magnitudes (N, NaN unknown), states (str or None)."""
    t = np.asarray(t, dtype=np.float64)
    n = int(t.shape[0])
    hold = hold_times(t, segment, cap_s=watchdog_s)
    forces, ons, counts = [], [], Counter()
    for f, st in ((psm1_force_n, psm1_state), (psm2_force_n, psm2_state)):
        f = np.asarray(f, dtype=np.float64).reshape(n)
        st = np.asarray(st, dtype=object).reshape(n)
        counts.update(s for s in st.tolist() if s is not None)
        known = np.isfinite(f)
        forces.append(np.where(known, f, np.nan))
        ons.append(known & (st == "active"))
    recorded = int(sum(np.count_nonzero(np.isfinite(f)) for f in forces))
    allf = np.concatenate(forces) if n else np.empty(0)
    on_vals = np.concatenate([f[o] for f, o in zip(forces, ons)]) if n else np.empty(0)
    impulse = float(sum(np.sum(np.where(o, f, 0.0) * hold) for f, o in zip(forces, ons)))
    return ForceSummary(
        n_samples=n,
        n_recorded=recorded,
        n_unknown=2 * n - recorded,
        peak_n=float(np.nanmax(allf)) if np.isfinite(allf).any() else float("nan"),
        mean_on_n=float(on_vals.mean()) if on_vals.size else float("nan"),
        on_s=float(np.sum(hold[ons[0] | ons[1]])) if n else 0.0,
        psm1_on_s=float(np.sum(hold[ons[0]])) if n else 0.0,
        psm2_on_s=float(np.sum(hold[ons[1]])) if n else 0.0,
        impulse_ns=impulse,
        states=dict(sorted(counts.items())),
    )


def session_watchdog_s(snapshot: dict[str, Any] | None, cfg: Any = None) -> float:
    """The watchdog the session ran with: its config snapshot's ``[haptics] watchdog_s``, else ``cfg``'s, else
    the default."""
    value = ((snapshot or {}).get("haptics") or {}).get("watchdog_s")
    if value is None:
        value = getattr(getattr(cfg, "haptics", None), "watchdog_s", None)
    try:
        value = float(value)
    except (TypeError, ValueError):
        return DEFAULT_WATCHDOG_S
    return value if 0 < value <= 1.0 else DEFAULT_WATCHDOG_S


def session_force_for(store: Any, session_id: int, cfg: Any = None) -> ForceSummary:
    """The force summary of one stored session (its own watchdog from its config snapshot)."""
    arr = store.force_arrays(session_id)
    info = store.get_session(session_id)
    return force_summary(arr.t_s, arr.psm1_force_n, arr.psm2_force_n, arr.psm1_state, arr.psm2_state,
                         segment=arr.segment, watchdog_s=session_watchdog_s(info.config_snapshot, cfg))
