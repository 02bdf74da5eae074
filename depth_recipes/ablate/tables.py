"""The grid's tables in the paper's layout (``tables.md``, report.html), and the one place where
a method is compared with its baseline: `compare_methods`."""

from __future__ import annotations

import statistics
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from ..files import atomic_write_text
from ..gates import GATES, constant_scores
from ..reporting import ERROR_VARIANCE, TABLE_METRICS, Table, delta_header, format_values
from ..stats import PairedComparison, holm, paired_comparison
from .collect import GridState, cell_folder, grid_state
from .paper import PAPER_ABS_REL, paper_change
from .schema import TREATED_RECIPES, Cell, Grid

__all__ = ["Comparison", "GridTable", "summarize", "compare_methods", "ablation_table", "delta_table", "grid_tables",
           "paper_delta",
           "unfinished_lines", "write_tables", "COMPARISON_NOTE"]

ALPHA = 0.05
MIN_PAIRS = 3  # the fewest paired seeds a summary draws a conclusion from
# What the Δ cells mean, for the tables' captions (it changes with compare_methods).
COMPARISON_NOTE = ("Δ: the treated method's mean paired difference from its baseline over the seeds both ran "
                   "(a seed's runs share initialisation and data order), in % of the baseline's mean (δ: in "
                   "percentage points), with its 95 % paired-t interval (the paired t-test's: it excludes 0 where "
                   "p < 0.05); * : paired t-test p < 0.05 after Holm's adjustment over the table's Δ cells")
"""What the tables' Δ cells mean, for their captions."""

Runs = Mapping[int, Mapping[str, float]]  # {seed: metrics} of one method on one (encoder, train → test)


@dataclass(frozen=True)
class Comparison:
    """One Δ cell: the paired statistics and the table-wide Holm-adjusted p-value."""

    stats: PairedComparison
    p_holm: float | None = None

    @property
    def significant(self) -> bool:
        return self.p_holm is not None and self.p_holm < ALPHA

    @property
    def change(self) -> float:
        return self.stats.change()

    def __str__(self) -> str:
        c = self.stats
        if c.n < 2:
            return f"{c.change():+.1f}{c.unit} (n=1)"
        if c.p_t is None:
            return f"{c.change():+.1f}{c.unit} (no spread)"
        return f"{c.change():+.1f}{c.unit} [{c.change(c.ci_low):+.1f}, {c.change(c.ci_high):+.1f}]" + \
            ("*" if self.significant else "")


def compare_methods(treated: Mapping[int, float], baseline: Mapping[int, float], metric: str) -> Comparison:
    """One Δ cell: ``treated`` against ``baseline`` on ``metric``, each ``{seed: value}``, paired by
    seed (`depth_recipes.stats.paired_comparison`). Every comparison in the grid's tables is
    computed here; `ablation_table` adds the Holm adjustment across its cells."""
    return Comparison(paired_comparison(treated, baseline, metric=metric))


def _with_holm(cells: list[Comparison]) -> list[Comparison]:
    adjusted = holm([c.stats.p_t for c in cells])
    return [replace(c, p_holm=p) for c, p in zip(cells, adjusted, strict=True)]


def ablation_table(rows: Mapping[str, Runs], comparisons: Sequence[tuple[str, str] | tuple[str, str, str]],
                   metrics: Sequence[tuple[str, str, float]] = TABLE_METRICS,
                   constant: Mapping[str, float] | None = None) -> tuple[Table, dict[str, list[Comparison]]]:
    """The paper's layout: a row per method, mean ± std over seeds (n: how many), and
    ``constant``'s scores (the constant prediction) as a last reference row. Returns the table and,
    per (treated, baseline[, label]) pair both of whose rows ran, the treated method's paired Δ
    cells by label, Holm-adjusted across all of them (`delta_table` lays them out)."""
    table = Table(["method", "n", *(h for _, h, _ in metrics)])
    order = list(rows)
    placed = [(max(order.index(c[0]), order.index(c[1])), c) for c in comparisons
              if rows.get(c[0]) and rows.get(c[1])]
    cells: dict[str, list[Comparison]] = {}
    for _, comparison in placed:
        treated, base = comparison[:2]
        label = comparison[2] if len(comparison) > 2 else f"{treated} vs {base}"
        cells[label] = [compare_methods({s: r[k] for s, r in rows[treated].items()},
                                        {s: r[k] for s, r in rows[base].items()}, k) for k, _, _ in metrics]
    flat = _with_holm([c for row in cells.values() for c in row])
    for label in cells:
        cells[label], flat = flat[: len(metrics)], flat[len(metrics):]
    for method, runs in rows.items():  # a method none of whose cells finished: a row of dashes
        table.add(method, len(runs), *(format_values([r[k] for r in runs.values()], s) if runs else "—"
                                       for k, _, s in metrics))
    if constant is not None:
        table.add("constant prediction (training median)", "",
                  *(format_values([constant[k]], s) if k in constant else "" for k, _, s in metrics))
    return table, cells


def delta_table(cells: Mapping[str, Sequence[Comparison]],
                metrics: Sequence[tuple[str, str, float]] = TABLE_METRICS) -> Table:
    """The Δ cells of `ablation_table`: a row per comparison (pairs: the seeds both ran)."""
    table = Table(["comparison", "pairs", *(delta_header(k, h) for k, h, _ in metrics)])
    for label, row in cells.items():
        table.add(label, row[0].stats.n, *map(str, row))
    return table


def summarize(label: str, comparisons: Sequence[Comparison], metrics: Sequence[tuple[str, str, float]],
              paper: float | None = None) -> str:
    """One sentence on a comparison's AbsRel cell, saying how sure it is: what its interval says
    about zero and, where given, about ``paper`` (the paper's Δ, in % of the baseline), in the
    words of `depth_recipes.stats.verdict`; Holm's adjustment; the sign-flip p; and the smallest
    difference the comparison detects with 80 % power."""
    index = [k for k, _, _ in metrics].index("abs_rel")
    cell = comparisons[index]
    c = cell.stats
    if c.n < 2 or c.p_t is None:
        return f"{label}: AbsRel {cell} from {c.n} pair(s): no interval, so no conclusion."
    if c.n < MIN_PAIRS:  # two pairs: the interval is 12.7 (t with 1 degree of freedom) standard errors wide
        return f"{label}: AbsRel {cell} from {c.n} pairs: too few for the interval to mean much, so no conclusion."
    words = c.verdict(paper)
    if paper is not None:
        words = words.replace("the paper's Δ", f"the paper's Δ ({paper:+.1f} %)", 1).replace(
            " (nor no difference)", ", nor no difference")
    side = "lower" if c.ci_high < 0 else "higher"
    if cell.significant:
        verdict = f"AbsRel is {side}, and the difference survives Holm's adjustment{words[len(side):]}"
    elif c.excludes_zero():
        verdict = f"the interval says {words}, but not after Holm's adjustment over the table: suggestive"
    else:
        verdict = words
    detectable = c.detectable()
    power = "" if detectable is None else f"; 80 % power at ±{c.change(detectable):.1f} {c.unit}"
    perm = "" if c.p_perm is None else f", sign-flip p = {c.p_perm:.2f}"
    holm = "p < 0.001" if cell.p_holm is not None and cell.p_holm < 0.001 else f"p = {cell.p_holm:.3f}"
    return f"{label}: AbsRel {cell} over {c.n} paired seeds; {verdict}. {holm} after Holm{perm}{power}."


def paper_delta(grid: Grid, treated: str, baseline: str, train: str, test: str) -> float | None:
    """The paper's AbsRel Δ (% of its baseline) for the grid's ``treated`` vs ``baseline`` on
    ``train`` → ``test``, where the grid runs the paper's comparison there: meta_only (Table 1) or
    meta_init (Tables 2-3) as the paper runs them against plain DSL
    (`depth_recipes.ablate.paper.PAPER_ABS_REL`); None elsewhere (a compute-matched DSL, a
    variant with its own overrides, a pair the paper does not report)."""

    t, b = grid.method(treated), grid.method(baseline)
    if t.recipe not in TREATED_RECIPES or t.overrides or b.recipe != "supervised" or b.overrides or b.match:
        return None
    values = PAPER_ABS_REL["table1" if t.recipe == "meta_only" else "tables23"].get((train, test))
    return None if values is None else paper_change(*values)


@dataclass(frozen=True)
class GridTable:
    """One (train → test) table of a grid, with what a reader needs beside it."""

    protocol: str  # "intra" or "cross"
    heading: str
    table: Table  # mean ± std per method
    deltas: Table  # the comparisons' paired Δ (no rows where no comparison ran)
    summary: list[str]  # one sentence per comparison, and the gates


def _gates(rows: Mapping[str, Runs], baselines: Sequence[str], protocol: str, constant: Mapping[str, float]) -> str:
    limit = GATES.get(protocol)
    if limit is None or "abs_rel" not in constant:
        return ""
    parts = []
    for label in baselines:
        if rows.get(label):
            ratio = statistics.mean(r["abs_rel"] for r in rows[label].values()) / constant["abs_rel"]
            parts.append(f"{label} {ratio:.2f}× ({'passes' if ratio <= limit else 'FAILS'})")
    return (f"Learning gate ({'intra-dataset' if protocol == 'intra' else 'zero-shot'}: the baseline's mean AbsRel "
            f"≤ {limit}× the constant prediction's {constant['abs_rel']:.3f}): " + "; ".join(parts) + ".")


def grid_tables(grid: Grid, out: Path, *, constants: bool = True, state: GridState | None = None) -> list[GridTable]:
    """One `GridTable` per (train → test), intra-dataset tables first, a row for each method with cells
    there (n = 0 where none finished); ``constants``: add the constant prediction's row and the
    learning gates (renders the test sets once; a training set whose data cannot be read gets none)."""
    results = (state or grid_state(grid, out)).finished
    metrics = (*TABLE_METRICS, ERROR_VARIANCE) if grid.error_variance else TABLE_METRICS
    encoders = list(dict.fromkeys(c.encoder for c in grid.cells))
    trains = list(dict.fromkeys(c.train for c in grid.cells))
    tables = []
    for train in trains:
        reference = _constant_scores(grid, train) if constants and any(c.train == train for c, _ in results) else {}
        for test in grid.test:
            rows: dict[str, dict[int, dict]] = {}
            comparisons, baselines = [], []
            papers: dict[str, float | None] = {}
            protocol = ""
            for encoder in encoders:
                prefix = f"{encoder} " if len(encoders) > 1 else ""
                for method in grid.methods:
                    runs = {c.seed: r[test] for c, r in results
                            if (c.method.id, c.encoder, c.train) == (method.id, encoder, train) and test in r}
                    if runs or any((c.method.id, c.encoder, c.train) == (method.id, encoder, train)
                                   for c in grid.cells):
                        rows[prefix + method.label] = runs
                    if runs:
                        protocol = next(iter(runs.values())).get("protocol", protocol)
                comparisons += [(prefix + grid.method(t).label, prefix + grid.method(b).label,
                                 f"{prefix}{grid.method(t).label} vs {grid.method(b).label}")
                                for t, b in grid.comparisons]
                papers.update({f"{prefix}{grid.method(t).label} vs {grid.method(b).label}":
                               paper_delta(grid, t, b, train, test) for t, b in grid.comparisons})
                baselines.append(prefix + grid.methods[0].label)
            if any(rows.values()):
                kind = "intra-dataset: no scaling" if protocol == "intra" else \
                    "zero-shot cross-dataset: median scaling, 10 m cap"
                constant = reference.get(test)
                table, cells = ablation_table(rows, comparisons, metrics, constant)
                summary = [summarize(label, row, metrics, papers.get(label)) for label, row in cells.items()]
                if constant is not None:
                    summary.append(_gates(rows, baselines, protocol, constant))
                tables.append(GridTable(protocol, f"{train} → {test} ({kind})", table, delta_table(cells, metrics),
                                        [s for s in summary if s]))
    return sorted(tables, key=lambda t: t.protocol != "intra")


def hosts_line(out: Path, finished: Sequence[Cell]) -> str | None:
    """Which hosts trained the finished cells (their machine.jsonl), or None where no cell recorded
    one: a seed fixes a trajectory only on one kind of host, so a reader should know when a grid
    mixed them."""
    hosts: Counter[str] = Counter()
    for cell in finished:
        machines = cell_folder(out, cell).read_machines()
        names = list(dict.fromkeys(f"{m.get('cpu')}, {m.get('cores')} cores" for m in machines))  # in order
        hosts[" then ".join(names) if names else "not recorded"] += 1
    if set(hosts) <= {"not recorded"}:
        return None
    return "Hosts (the cells' machine.jsonl): " + "; ".join(
        f"{name}: {count} cell{'s' * (count != 1)}" for name, count in hosts.most_common()) + "."


def _constant_scores(grid: Grid, train: str) -> dict:
    """The constant prediction's scores for ``train``'s cells ({} where its data cannot be read: its
    cells failed on it, and the tables go on without the reference row)."""
    try:
        return constant_scores(next(c for c in grid.cells if c.train == train).recipe().config)
    except (ValueError, TypeError, OSError):
        return {}


def unfinished_lines(grid: Grid, out: Path, state: GridState) -> list[str]:
    """The sentences naming the cells the tables lack: flagged ones (finished, kept out) and the
    rest with why (failed with status.json's message, damaged, another config, not finished); and the
    finished cells that skipped some of their updates (in the tables)."""
    from ..training.run_folder import MAX_SKIPPED_SHARE, DamagedFileError
    from .status import read_status

    try:
        status = read_status(out)
    except DamagedFileError:
        status = {}
    lines = []
    if state.flagged:
        lines.append(f"Flagged ({len(state.flagged)}, finished but not in the tables): " + "; ".join(
            f"{cell.name} ({flag})" for cell, _, flag in state.flagged) + ".")
    if state.skipped:
        lines.append(f"Skipped updates ({len(state.skipped)}, in the tables: at most {MAX_SKIPPED_SHARE:.0%} of a "
                     "run's updates may be skipped): " + "; ".join(f"{cell.name} ({100 * share:.3g} %)"
                                                                  for cell, share in state.skipped) + ".")
    why = {cell.name: f"damaged: {problem}" for cell, problem in state.damaged}
    why.update({cell.name: "finished with another config" for cell in state.other_config})
    for cell in state.missing:
        recorded = status.get(cell.name, {})
        why[cell.name] = (f"failed: {recorded.get('message')}" if recorded.get("status") == "failed"
                          else "not finished")
    if why:
        names = [cell.name for cell in grid.cells if cell.name in why]
        lines.append(f"Not finished ({len(names)}): " + "; ".join(f"{name} ({why[name]})" for name in names) + ".")
    return lines


def write_tables(grid: Grid, out: Path, state: GridState | None = None) -> Path:
    """``tables.md``: the paper's layout, one table per (train → test), intra-dataset first, after
    the count of finished cells and the names of the others."""
    state = state or grid_state(grid, out)
    finished = [cell for cell, _ in state.finished]
    seeds = sorted({c.seed for c in grid.cells})
    lines = [f"# {grid.name}", ""]
    if grid.description:
        lines += [grid.description, ""]
    lines += [f"{len(finished)} of {len(grid.cells)} cells finished; seeds {seeds}. MAE and RMSE in metres, δ in %; "
              f"↓/↑: lower/higher is better. {COMPARISON_NOTE}.", ""]
    lines += [line for text in unfinished_lines(grid, out, state) for line in (text, "")]
    hosts = hosts_line(out, finished)
    if hosts:
        lines += [hosts, ""]
    sections = {"intra": "## Intra-dataset", "cross": "## Zero-shot cross-dataset"}
    current = None
    for number, entry in enumerate(grid_tables(grid, out, state=state)):
        if sections.get(entry.protocol, entry.protocol) != current:
            current = sections.get(entry.protocol, entry.protocol)
            lines += [current, ""]
        absolute, change = table_captions(entry, 2 * number + 1)
        lines += [f"### {entry.heading}", "", absolute, "", entry.table.to_markdown(), ""]
        if entry.deltas.rows:
            lines += [change, "", entry.deltas.to_markdown(), ""]
        lines += [*(f"* {s}" for s in entry.summary), ""]
    return atomic_write_text(out / "tables.md", "\n".join(lines))


def table_captions(entry: GridTable, number: int) -> tuple[str, str]:
    """One-sentence captions of an entry's two tables, numbered ``number`` and ``number + 1``."""
    pair = entry.heading.split(" (")[0]
    return (f"**Table {number}.** {pair}: each method's mean ± std over its seeds (n).",
            f"**Table {number + 1}.** {pair}: each comparison's paired Δ with its 95 % paired-t interval "
            "(* Holm-adjusted p < 0.05).")
