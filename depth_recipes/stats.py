"""Paired comparisons of two methods over seeds: the statistics every results table states.

Runs with the same seed share their initialisation and data order, so a method's score and its
baseline's on one seed form a pair, and the question is whether the *paired differences* are
centred away from zero. For each comparison this module gives

* the mean paired difference and its relative size (percent of the baseline's mean; for
  percentages such as δ1 the difference itself, in percentage points),
* a bootstrap confidence interval of the mean difference (percentile method, seeded: the same
  numbers every time),
* the paired t-test's p-value and, as a check that does not assume normality, the Wilcoxon
  signed-rank test's (with 5 pairs its smallest two-sided p is 0.0625: it cannot reach 0.05),
* the effect size d_z = mean / sd of the differences,
* the smallest difference the paired t-test would detect with a given power at this n and this
  spread (`PairedComparison.detectable`): what a "no difference shown" can rule out,

and `holm` adjusts a table's p-values for multiplicity (Holm's step-down method, which
controls the family-wise error rate). With no spread in the differences (all seeds agree
exactly) no test is defined: p is reported as ``None``, never as 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["PairedComparison", "paired_comparison", "holm", "PERCENT_METRICS"]

# Metrics that are percentages: their change is reported in percentage points, not relative.
PERCENT_METRICS = ("delta1", "delta2", "delta3")
"""The metrics that are fractions: their changes are reported in percentage points, not relative."""


@dataclass(frozen=True)
class PairedComparison:
    """``method − baseline`` over ``n`` paired seeds (lower is better for errors)."""

    n: int
    mean_diff: float
    ci_low: float
    ci_high: float
    baseline_mean: float
    p_t: float | None  # paired t-test, two-sided; None: undefined (n < 2 or no spread)
    p_wilcoxon: float | None
    effect_size: float | None  # d_z; None when the differences have no spread
    points: bool = False  # the metric is a percentage: changes are in percentage points
    spread: float = 0.0  # standard deviation of the paired differences (ddof = 1)

    def change(self, value: float | None = None) -> float:
        """``value`` (default: the mean difference) as a change: % of the baseline, or percentage
        points for the fractions of `PERCENT_METRICS` (stored in [0, 1])."""
        value = self.mean_diff if value is None else value
        if self.points:
            return 100.0 * value
        return 100.0 * value / self.baseline_mean if self.baseline_mean else math.nan

    @property
    def unit(self) -> str:
        return "pp" if self.points else "%"

    def excludes_zero(self) -> bool:
        """The confidence interval lies on one side of zero."""
        return self.ci_low > 0 or self.ci_high < 0

    def detectable(self, power: float = 0.8, alpha: float = 0.05) -> float | None:
        """The smallest true mean difference (in the metric's units, like ``mean_diff``) that a
        two-sided paired t-test at level ``alpha`` detects with probability ``power``, for ``n``
        pairs whose differences spread as these did (the noncentral t distribution). ``None``
        where no test is defined (n < 2 or no spread). ``change(c.detectable())`` gives it in %.

        >>> c = paired_comparison([0.30, 0.28, 0.33, 0.31, 0.29], [0.33, 0.30, 0.34, 0.35, 0.30])
        >>> round(c.detectable() / c.spread, 2)  # 5 pairs: d_z = 1.68
        1.68
        """
        if not 0 < alpha < 1:
            raise ValueError(f"Invalid alpha: {alpha}")
        if not alpha < power < 1:  # with no difference at all the test already fires with probability alpha
            raise ValueError(f"Invalid power: {power} (must lie between alpha = {alpha} and 1)")
        if self.n < 2 or self.effect_size is None:
            return None
        from scipy import optimize, stats

        df = self.n - 1
        critical = float(stats.t.ppf(1 - alpha / 2, df))

        def shortfall(d_z: float) -> float:
            shift = d_z * math.sqrt(self.n)
            lower = float(stats.nct.sf(critical, df, -shift))  # the wrong-sign tail; NaN when negligible
            return float(stats.nct.sf(critical, df, shift)) + (0.0 if math.isnan(lower) else lower) - power

        high = 1.0
        while shortfall(high) < 0:
            high *= 2
        return optimize.brentq(shortfall, 0.0, high) * self.spread


def _pairs(method: Mapping | Sequence, baseline: Mapping | Sequence) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(method, Mapping) != isinstance(baseline, Mapping):
        raise TypeError("Pass both scores as mappings seed -> value, or both as sequences in seed order")
    if isinstance(method, Mapping):
        seeds = sorted(set(method) & set(baseline))
        if not seeds:
            raise ValueError(f"No seed in common: method has {sorted(method)}, baseline has {sorted(baseline)}")
        a = [method[s] for s in seeds]
        b = [baseline[s] for s in seeds]
    else:
        if len(method) != len(baseline):
            raise ValueError(f"Unpaired scores: {len(method)} method values, {len(baseline)} baseline values")
        a, b = list(method), list(baseline)
    a_arr, b_arr = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a_arr.size == 0:
        raise ValueError("No scores to compare")
    if not (np.isfinite(a_arr).all() and np.isfinite(b_arr).all()):
        raise ValueError("Scores must be finite (a diverged run has no score to compare)")
    return a_arr, b_arr


def paired_comparison(method: Mapping | Sequence, baseline: Mapping | Sequence, *, metric: str = "",
                      confidence: float = 0.95, resamples: int = 10_000, seed: int = 0) -> PairedComparison:
    """Compare ``method`` with ``baseline`` seed by seed (mappings are paired by their keys).

    >>> c = paired_comparison({0: 0.30, 1: 0.31, 2: 0.29}, {0: 0.33, 1: 0.33, 2: 0.32})
    >>> round(c.mean_diff, 3), c.n
    (-0.027, 3)
    """
    if not 0 < confidence < 1:
        raise ValueError(f"Invalid confidence: {confidence}")
    if resamples < 1:
        raise ValueError(f"Invalid resamples: {resamples}")
    from scipy import stats

    a, b = _pairs(method, baseline)
    diff = a - b
    n, mean = diff.size, float(diff.mean())
    spread = float(diff.std(ddof=1)) if n > 1 else 0.0
    if n > 1 and spread > 1e-12 * max(1.0, abs(mean)):
        rng = np.random.default_rng(seed)
        means = diff[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
        tail = 100 * (1 - confidence) / 2
        low, high = (float(v) for v in np.percentile(means, [tail, 100 - tail]))
        p_t = float(stats.ttest_rel(a, b).pvalue)
        p_w = float(stats.wilcoxon(diff).pvalue) if np.count_nonzero(diff) else None
        effect = mean / spread
    else:  # one pair, or every seed the same difference: no interval, no test
        low = high = mean
        p_t = p_w = effect = None
    return PairedComparison(n, mean, low, high, float(b.mean()), p_t, p_w, effect, metric in PERCENT_METRICS,
                            spread)


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm-adjusted p-values (step-down, family-wise error); ``None`` entries stay ``None``."""
    indexed = sorted((p, i) for i, p in enumerate(pvalues) if p is not None)
    for p, _ in indexed:
        if not 0 <= p <= 1 or math.isnan(p):
            raise ValueError(f"Invalid p-value: {p}")
    adjusted: list[float | None] = [None] * len(pvalues)
    running, m = 0.0, len(indexed)
    for rank, (p, i) in enumerate(indexed):
        running = max(running, min(1.0, (m - rank) * p))
        adjusted[i] = running
    return adjusted
