"""The grid's tables in the paper's layout (``tables.md``, report.html), and the one place where
a method is compared with its baseline: :func:`compare_methods`."""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..files import atomic_write_text
from ..report import ERROR_VARIANCE, TABLE_METRICS, Table, change_percent, format_values
from .collect import finished_results
from .schema import Grid

__all__ = ["Comparison", "compare_methods", "welch_p_value", "ablation_table", "grid_tables", "write_tables",
           "COMPARISON_NOTE"]

# What the Δ% cells mean, for the tables' captions (it changes with compare_methods).
COMPARISON_NOTE = ("Δ%: the treated row's change against the baseline (lower is better for MAE, AbsRel, RMSE; "
                   "higher for δ); * : Welch's t-test over the seeds gives p < 0.05")

Runs = Mapping[int, Mapping[str, float]]  # {seed: metrics} of one method on one (encoder, train → test)


@dataclass(frozen=True)
class Comparison:
    change: float  # the treated mean's change against the baseline mean, in %
    significant: bool

    def __str__(self) -> str:
        return f"{self.change:+.1f}%{'*' if self.significant else ''}"


def welch_p_value(a: Sequence[float], b: Sequence[float]) -> float:
    """Welch's two-sided t-test p-value of two seed samples; NaN with fewer than two of either."""
    if len(a) < 2 or len(b) < 2:
        return math.nan
    if statistics.stdev(a) == 0 and statistics.stdev(b) == 0:
        return 0.0 if statistics.mean(a) != statistics.mean(b) else 1.0
    from scipy.stats import ttest_ind

    return float(ttest_ind(a, b, equal_var=False).pvalue)


def compare_methods(treated: Mapping[int, float], baseline: Mapping[int, float], metric: str,
                    alpha: float = 0.05) -> Comparison:
    """One Δ% cell: ``treated`` against ``baseline`` on ``metric``, each ``{seed: value}``.

    Every comparison in the grid's tables is computed here (seeds kept, so a paired test can
    take their place): the change of the means, marked where Welch's t-test gives p < ``alpha``.
    """
    a, b = list(treated.values()), list(baseline.values())
    return Comparison(change_percent(statistics.mean(a), statistics.mean(b)), welch_p_value(a, b) < alpha)


def ablation_table(rows: Mapping[str, Runs], comparisons: Sequence[tuple[str, str] | tuple[str, str, str]],
                   metrics: Sequence[tuple[str, str, float]] = TABLE_METRICS) -> Table:
    """The paper's layout: a row per method, mean ± std over seeds (n: how many), and per
    (treated, baseline[, label]) pair the treated row's change in %, right below the later of
    the two rows."""
    table = Table(["method", "n", *(h for _, h, _ in metrics)])
    order = list(rows)
    placed = [(max(order.index(c[0]), order.index(c[1])), c) for c in comparisons
              if rows.get(c[0]) and rows.get(c[1])]
    for index, (method, runs) in enumerate(rows.items()):
        table.add(method, len(runs), *(format_values([r[k] for r in runs.values()], s) for k, _, s in metrics))
        for _, comparison in (p for p in placed if p[0] == index):
            treated, base = comparison[:2]
            label = comparison[2] if len(comparison) > 2 else f"{treated} vs {base}"
            table.add(f"{label}, Δ%", "", *(
                compare_methods({s: r[k] for s, r in rows[treated].items()},
                                {s: r[k] for s, r in rows[base].items()}, k) for k, _, _ in metrics))
    return table


def grid_tables(grid: Grid, out: Path) -> list[tuple[str, str, Table]]:
    """(protocol, heading, table) per (train → test), intra-dataset tables first."""
    results = finished_results(grid, out)
    metrics = (*TABLE_METRICS, ERROR_VARIANCE) if grid.error_variance else TABLE_METRICS
    encoders = list(dict.fromkeys(c.encoder for c in grid.cells))
    trains = list(dict.fromkeys(c.train for c in grid.cells))
    tables = []
    for train in trains:
        for test in grid.test:
            rows: dict[str, dict[int, dict]] = {}
            comparisons = []
            protocol = ""
            for encoder in encoders:
                prefix = f"{encoder} " if len(encoders) > 1 else ""
                for method in grid.methods:
                    runs = {c.seed: r[test] for c, r in results
                            if (c.method.id, c.encoder, c.train) == (method.id, encoder, train) and test in r}
                    if runs:
                        rows[prefix + method.label] = runs
                        protocol = next(iter(runs.values())).get("protocol", protocol)
                comparisons += [(prefix + grid.method(t).label, prefix + grid.method(b).label,
                                 f"{grid.method(t).label} vs {grid.method(b).label}") for t, b in grid.comparisons]
            if rows:
                kind = "intra-dataset" if protocol == "intra" else "zero-shot cross-dataset: median scaling, 10 m cap"
                tables.append((protocol, f"{train} → {test} ({kind})", ablation_table(rows, comparisons, metrics)))
    return sorted(tables, key=lambda t: t[0] != "intra")


def write_tables(grid: Grid, out: Path) -> Path:
    """``tables.md``: the paper's layout, one table per (train → test), intra-dataset first."""
    finished = len(finished_results(grid, out))
    seeds = sorted({c.seed for c in grid.cells})
    lines = [f"# {grid.name}", ""]
    if grid.description:
        lines += [grid.description, ""]
    lines += [f"{finished} of {len(grid.cells)} cells finished; seeds {seeds}. Each row: mean ± std over "
              f"the seeds (n: how many); δ in %. {COMPARISON_NOTE}.", ""]
    sections = {"intra": "## Intra-dataset", "cross": "## Zero-shot cross-dataset"}
    current = None
    for protocol, heading, table in grid_tables(grid, out):
        if sections.get(protocol, protocol) != current:
            current = sections.get(protocol, protocol)
            lines += [current, ""]
        lines += [f"### {heading}", "", table.to_markdown(), ""]
    return atomic_write_text(out / "tables.md", "\n".join(lines))
