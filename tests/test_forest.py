"""The forest plot (depth_recipes.ablate.forest) shows the tables' numbers: its rows, the intervals
it draws and the values it prints are the Δ cells that ablation_table writes into tables.md."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from depth_recipes.ablate.forest import (
    ForestRow,
    forest_figure,
    forest_rows,
    paper_change,
    read_results,
    results_rows,
    scores,
)
from depth_recipes.ablate.tables import ablation_table, delta_table

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = "recipe,encoder,train,test,seed,abs_rel,protocol,method,label,cell"


def synthetic_results(path: Path) -> list[dict[str, str]]:
    """A results.csv of two methods, two test sets, five seeds (and one unpaired seed)."""
    rng = np.random.default_rng(3)
    lines = [COLUMNS]
    for test, protocol, level in (("synthetic/hm3d", "intra", 0.45), ("synthetic/va", "cross", 0.33)):
        for seed in range(5):
            base = level + 0.02 * rng.standard_normal()
            for method, value in (("dsl", base), ("meta_init", base * (1.03 + 0.02 * rng.standard_normal()))):
                lines.append(f"r,resnet18,synthetic/hm3d,{test},{seed},{value!r},{protocol},{method},{method},c")
    lines.append("r,resnet18,synthetic/hm3d,synthetic/va,7,0.9,cross,meta_init,meta_init,c")  # no DSL seed 7
    path.write_text("\n".join(lines) + "\n")
    return read_results(path)


def table_cells(rows, test: str) -> str:
    """The AbsRel Δ cell of ablation_table (what tables.md prints) for meta_init vs dsl on ``test``."""
    runs = {m: {int(r["seed"]): {"abs_rel": float(r["abs_rel"])} for r in rows
                if r["method"] == m and r["test"] == test} for m in ("dsl", "meta_init")}
    metrics = [("abs_rel", "AbsRel ↓", 1.0)]
    _, cells = ablation_table(runs, [("meta_init", "dsl")], metrics=metrics)
    table = delta_table(cells, metrics)
    [row] = table.rows
    return row[table.header.index("ΔAbsRel (%) ↓")]


def drawn_intervals(figure: Figure) -> list[tuple[float, float]]:
    """The (low, high) of every horizontal interval bar on the figure's first axes, top to bottom."""
    bars = [line for line in figure.axes[0].lines if len(line.get_xdata()) == 2
            and line.get_ydata()[0] == line.get_ydata()[1]]
    return [tuple(sorted(map(float, b.get_xdata()))) for b in sorted(bars, key=lambda b: -b.get_ydata()[0])]


def test_the_figures_intervals_are_the_tables_numbers(tmp_path):
    rows = synthetic_results(tmp_path / "results.csv")
    forest = forest_rows(rows, "meta_init", "dsl", group="G", paper={("synthetic/hm3d", "synthetic/va"): -7.4})
    assert [r.label for r in forest] == ["HM3D → HM3D", "HM3D → VA"]
    assert [r.comparison.stats.n for r in forest] == [5, 5]  # seed 7 has no DSL to pair with
    assert [r.muted for r in forest] == [True, False] and [r.paper for r in forest] == [None, -7.4]
    for row, test in zip(forest, ("synthetic/hm3d", "synthetic/va"), strict=True):
        cell = table_cells(rows, test)
        assert cell.rstrip("*") == row.text
        mean, low, high = map(float, re.match(r"([+-][\d.]+)% \[([+-][\d.]+), ([+-][\d.]+)\]", cell).groups())
        assert (round(row.change, 1), *(round(v, 1) for v in row.interval)) == (mean, low, high)
    figure = forest_figure(forest)
    assert isinstance(figure, Figure)
    assert drawn_intervals(figure) == [pytest.approx(r.interval) for r in forest]
    printed = [t.get_text() for t in figure.axes[0].texts]
    assert printed == [r.text.replace("-", "−") for r in forest]
    diamonds = [line for line in figure.axes[0].lines if line.get_marker() == "D"]
    assert [float(d.get_xdata()[0]) for d in diamonds] == [-7.4]


def test_panels_share_their_rows(tmp_path):
    rows = synthetic_results(tmp_path / "results.csv")
    left = forest_rows(rows, "meta_init", "dsl", group="G")
    right = forest_rows(rows, "dsl", "meta_init", group="G")
    figure = forest_figure({"a": left, "b": right})
    assert len(figure.axes) == 2
    assert [t.get_text() for t in figure.axes[0].get_yticklabels()] == ["G", "HM3D → HM3D", "HM3D → VA"]
    assert drawn_intervals(figure)[1] == pytest.approx(left[1].interval)


def test_scores_refuse_two_rows_of_one_seed(tmp_path):
    rows = synthetic_results(tmp_path / "results.csv")
    assert len(scores(rows, "dsl", encoder="resnet18", train="synthetic/hm3d", test="synthetic/va")) == 5
    with pytest.raises(ValueError, match="two rows"):
        scores([*rows, rows[0]], "dsl", encoder="resnet18", train="synthetic/hm3d", test="synthetic/hm3d")


def test_the_results_page_figure_is_the_archived_tables():
    # Every Δ the page's plot shows is a Δ cell of its grid's committed tables.md.
    panels = results_rows(ROOT / "docs" / "grids")
    tables = {name: (ROOT / "docs" / "grids" / name / "tables.md").read_text()
              for name in ("bench_table1", "bench_tables23", "bench_tables23_standin")}
    rows: list[ForestRow] = [row for panel in panels.values() for row in panel]
    assert len(rows) == 32
    for row in rows:
        name = "bench_table1" if row.group.startswith("Table 1") else \
            "bench_tables23_standin" if "stand-in" in row.group else "bench_tables23"
        assert f"AbsRel {row.text}" in tables[name], (row.group, row.label, row.text)
    assert round(paper_change(0.538, 0.430), 1) == -20.1  # Table 1, Replica → VA
