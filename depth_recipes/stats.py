"""Paired comparisons of two methods over seeds: the statistics every results table states.

Runs with the same seed share their initialisation and data order, so a method's score and its
baseline's on one seed form a pair, and the question is whether the *paired differences* are
centred away from zero. For each comparison this module gives

* the mean paired difference and its relative size (percent of the baseline's mean; for
  percentages such as δ1 the difference itself, in percentage points),
* the paired Student-t confidence interval of the mean difference (mean ± t(1 − α/2, n − 1) ×
  sd / √n): the interval the paired t-test's p belongs to, so it excludes zero exactly where that
  test's p < α,
* the paired t-test's p-value and, as checks that do not assume normality, the exact sign-flip
  permutation test's (every one of the 2ⁿ sign patterns up to `EXACT_SIGN_FLIPS` pairs, a seeded
  Monte Carlo sample above) and the Wilcoxon signed-rank test's; with 5 pairs neither of these can
  go below 0.0625, so neither can reach 0.05,
* the effect size d_z = mean / sd of the differences,
* the smallest difference the paired t-test would detect with a given power at this n and this
  spread (`PairedComparison.detectable`): what a "no difference shown" can rule out,
* `verdict`: what an interval says about zero and about the paper's Δ, in the words the tables and
  docs use,

and `holm` adjusts a table's p-values for multiplicity (Holm's step-down method, which
controls the family-wise error rate). With no spread in the differences (all seeds agree
exactly) no test is defined: p is reported as ``None``, never as 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["PairedComparison", "paired_comparison", "sign_flip_pvalue", "verdict", "holm", "PERCENT_METRICS",
           "EXACT_SIGN_FLIPS"]

# Metrics that are percentages: their change is reported in percentage points, not relative.
PERCENT_METRICS = ("delta1", "delta2", "delta3")
"""The metrics that are fractions: their changes are reported in percentage points, not relative."""

EXACT_SIGN_FLIPS = 16
"""Up to this many pairs the sign-flip p enumerates all 2ⁿ sign patterns; above, a seeded sample."""


@dataclass(frozen=True)
class PairedComparison:
    """``method − baseline`` over ``n`` paired seeds (lower is better for errors); ``ci_low`` and
    ``ci_high`` bound the paired Student-t interval of the mean difference."""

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
    p_perm: float | None = None  # sign-flip permutation test, two-sided; None where p_t is
    confidence: float = 0.95  # the interval's level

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

    def verdict(self, paper: float | None = None) -> str:
        """`verdict` of this interval, in the units of `change` (``paper``: the paper's Δ in them)."""
        return verdict(self.change(self.ci_low), self.change(self.ci_high), paper)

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
    ``confidence``: the interval's level; ``resamples`` and ``seed``: the sign-flip test's Monte
    Carlo sample above `EXACT_SIGN_FLIPS` pairs.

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
        half = float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * spread / math.sqrt(n)
        low, high = mean - half, mean + half
        p_t = float(stats.ttest_rel(a, b).pvalue)
        p_w = float(stats.wilcoxon(diff).pvalue) if np.count_nonzero(diff) else None
        p_perm: float | None = sign_flip_pvalue(diff, resamples=resamples, seed=seed)
        effect = mean / spread
    else:  # one pair, or every seed the same difference: no interval, no test
        low = high = mean
        p_t = p_w = p_perm = effect = None
    return PairedComparison(n, mean, low, high, float(b.mean()), p_t, p_w, effect, metric in PERCENT_METRICS,
                            spread, p_perm, confidence)


def sign_flip_pvalue(diff: Sequence[float] | np.ndarray, *, resamples: int = 10_000, seed: int = 0) -> float:
    """The two-sided sign-flip permutation p of paired differences ``diff``: under "no effect" each
    difference is as likely negative as positive, so p is the share of the 2ⁿ sign patterns whose
    |sum| is at least the observed |sum| (for a fixed sum of squares, the t statistic's order).
    Exact up to `EXACT_SIGN_FLIPS` pairs; above, ``resamples`` random patterns (seeded), counted
    with the observed one, (1 + hits) / (1 + resamples), which never gives 0.

    >>> sign_flip_pvalue([-0.03, -0.02, -0.01, -0.04, -0.01])  # 5 pairs, all one sign: 2 of 32
    0.0625
    """
    values = np.asarray(diff, dtype=float)
    if values.ndim != 1 or values.size == 0 or not np.isfinite(values).all():
        raise ValueError(f"Invalid diff: {diff!r} (a non-empty sequence of finite differences)")
    if resamples < 1:
        raise ValueError(f"Invalid resamples: {resamples}")
    observed = abs(float(values.sum()))
    tolerance = 1e-12 * max(1.0, float(np.abs(values).sum()))  # sums equal up to rounding count as equal
    n = values.size
    if n <= EXACT_SIGN_FLIPS:
        patterns = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1  # every sign pattern, one per row
        sums = np.abs((1 - 2 * patterns) @ values)
        return float(np.count_nonzero(sums >= observed - tolerance)) / 2 ** n
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, resamples, 4096):  # in chunks: resamples x n signs at once can be large
        signs = rng.choice((-1.0, 1.0), size=(min(4096, resamples - start), n))
        hits += int(np.count_nonzero(np.abs(signs @ values) >= observed - tolerance))
    return (1 + hits) / (1 + resamples)


def verdict(low: float, high: float, paper: float | None = None) -> str:
    """What the interval [``low``, ``high``] of a difference (treated − baseline) says about zero
    and, where given, about ``paper`` (the paper's Δ, in the same units):

    * it covers 0 and the paper's Δ: "not shown: cannot rule out the paper's Δ (nor no difference)";
    * it covers 0 only: "no difference shown; rules out the paper's Δ" ("no difference shown"
      without a paper's Δ);
    * it excludes 0: "lower" or "higher", then "the paper's Δ lies inside the interval", or
      "by more/less than the paper's Δ; rules out the paper's Δ" (on the paper's side of 0), or
      "rules out the paper's Δ" (on the other side).

    >>> verdict(-10.8, 20.1, -4.3)
    "not shown: cannot rule out the paper's Δ (nor no difference)"
    """
    if not low <= high:
        raise ValueError(f"Invalid interval: [{low}, {high}]")
    covers_zero = low <= 0 <= high
    covers_paper = paper is not None and low <= paper <= high
    if covers_zero and covers_paper:
        return "not shown: cannot rule out the paper's Δ (nor no difference)"
    if covers_zero:
        return "no difference shown" + ("; rules out the paper's Δ" if paper is not None else "")
    side = "lower" if high < 0 else "higher"
    if paper is None:
        return side
    if covers_paper:
        return f"{side}; the paper's Δ lies inside the interval"
    if paper != 0 and (paper < 0) == (high < 0):  # on the paper's side of zero: beyond it, or short of it
        beyond = high < paper if paper < 0 else low > paper
        return f"{side}, by {'more' if beyond else 'less'} than the paper's Δ; rules out the paper's Δ"
    return f"{side}; rules out the paper's Δ"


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
