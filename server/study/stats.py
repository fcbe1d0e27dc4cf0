"""Paired statistics of the study: Wilcoxon signed-rank test (scipy) and the paper's significance stars.

Small samples, stated in every row: ``scipy.stats.wilcoxon`` with ``zero_method="wilcox"`` (scipy's default;
the paper names none) drops pairs whose difference is zero before ranking, so the test runs on the
*effective* n (``n_effective``), which can be smaller than the pairs in the table (``n``). With ``n_effective``
nonzero differences the smallest two-sided p the exact test can give is ``2 / 2**n_effective`` (every
difference of one sign): 0.125 for 4, 0.0625 for 5, 0.03125 for 6. Below 6, no p under 0.05 is possible and the
row carries a ``warning`` saying so.

Stars, exactly as the caption of the paper's user-result figure:
    ns: 0.05 < p <= 1,  *: 0.01 < p <= 0.05,  **: 0.001 < p <= 0.01,  ***: 0.0001 < p <= 0.001,  ****: p <= 0.0001
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
from scipy import stats as _scipy_stats


def significance_stars(p: float) -> str:
    """``ns``, ``*``, ``**``, ``***`` or ``****`` for a p-value; ``n/a`` for NaN (no test possible)."""
    if p is None or not math.isfinite(float(p)):
        return "n/a"
    p = float(p)
    if p < 0 or p > 1:
        raise ValueError(f"p-value must be in [0, 1], got {p}")
    if p <= 0.0001:
        return "****"
    if p <= 0.001:
        return "***"
    if p <= 0.01:
        return "**"
    if p <= 0.05:
        return "*"
    return "ns"


ZERO_METHOD = "wilcox"
"""``scipy.stats.wilcoxon``'s ``zero_method``: zero differences are dropped (scipy's default)."""
ALPHA = 0.05


def min_two_sided_p(n_effective: int) -> float:
    """The smallest two-sided p of the exact signed-rank test with ``n_effective`` nonzero differences."""
    return 1.0 if n_effective <= 0 else min(1.0, 2.0 / 2.0**n_effective)


@dataclass(frozen=True)
class PairedTest:
    """Wilcoxon signed-rank test of paired control/AR values (one pair per subject)."""

    n: int
    """Pairs used (pairs with a NaN on either side are dropped)."""
    mean_control: float
    mean_ar: float
    sd_control: float
    sd_ar: float
    statistic: float
    p_value: float
    stars: str
    n_effective: int = 0
    """Pairs the test ranked: ``n`` minus the pairs with a zero difference (``ZERO_METHOD``)."""
    zero_method: str = ZERO_METHOD
    min_p: float = 1.0
    """The smallest p this ``n_effective`` allows (``min_two_sided_p``)."""
    warning: str | None = None
    """Set when no p below ``ALPHA`` is possible (or no test could run)."""

    def to_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def wilcoxon_paired(control: Sequence[float], ar: Sequence[float]) -> PairedTest:
    """Two-sided Wilcoxon signed-rank test of ``ar - control`` (``scipy.stats.wilcoxon``, ``ZERO_METHOD``).

    Pairs with a NaN on either side are dropped (``n`` counts the rest); zero differences are dropped by the
    test (``n_effective`` counts the rest). When every difference is zero the test is undefined; this returns
    p = 1 (no evidence of a difference). With no pair left, p is NaN and the stars ``n/a``.
    """
    c = np.asarray(control, dtype=np.float64)
    a = np.asarray(ar, dtype=np.float64)
    if c.shape != a.shape or c.ndim != 1:
        raise ValueError(f"control and ar must be paired (N,) arrays, got {c.shape} and {a.shape}")
    keep = np.isfinite(c) & np.isfinite(a)
    c, a = c[keep], a[keep]
    n = int(c.size)

    def _sd(x: np.ndarray) -> float:
        return float(x.std(ddof=1)) if x.size > 1 else float("nan")

    mean_c = float(c.mean()) if n else float("nan")
    mean_a = float(a.mean()) if n else float("nan")
    n_eff = int(np.count_nonzero(a - c))
    if n == 0:
        statistic, p = float("nan"), float("nan")
    elif n_eff == 0:
        statistic, p = 0.0, 1.0
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # small-n / ties notices; the p-value is what we report
            res = _scipy_stats.wilcoxon(a, c, zero_method=ZERO_METHOD)
        statistic, p = float(res.statistic), float(res.pvalue)
    min_p = min_two_sided_p(n_eff)
    warning = None
    if n == 0:
        warning = "no subject has both modalities: no test"
    elif min_p > ALPHA:
        dropped = f" ({n - n_eff} of {n} pairs have a zero difference and are dropped)" if n_eff < n else ""
        warning = (
            f"effective n = {n_eff}{dropped}: the smallest possible p is {min_p:.4g}, so no p below {ALPHA} "
            "is possible"
        )
    return PairedTest(n, mean_c, mean_a, _sd(c), _sd(a), statistic, p, significance_stars(p), n_eff, ZERO_METHOD,
                      min_p, warning)
