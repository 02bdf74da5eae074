"""Forest plots of a grid's paired comparisons: each Δ AbsRel (%) with its 95 % paired-t interval.

A row is one (encoder, train → test) comparison of a treated method with its baseline, computed
from a grid's ``results.csv`` by `depth_recipes.ablate.tables.compare_methods`, the function
behind every Δ cell of the grid's ``tables.md``: the plot's numbers are the tables' numbers.
`forest_figure` draws rows on matplotlib's object API (`matplotlib.figure.Figure`, no
pyplot state), with the paper's Δ marked beside ours where the paper reports one.
`results_figure` is the figure at the top of docs/results.md (``examples/forest_plot.py``
writes it to ``docs/results_forest.png``).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .paper import PAPER_ABS_REL, paper_change
from .tables import Comparison, compare_methods

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["ForestRow", "read_results", "scores", "forest_rows", "forest_figure", "paper_change", "PAPER_ABS_REL",
           "results_rows", "results_figure"]

SHORT_NAMES = {"hm3d": "HM3D", "va": "VA", "nyu": "NYU", "replica": "Replica", "hypersim": "Hypersim"}


def _short(dataset: str) -> str:
    name = dataset.rsplit("/", 1)[-1]
    return SHORT_NAMES.get(name, name)


@dataclass(frozen=True)
class ForestRow:
    """One comparison on the plot: ``label`` (e.g. "HM3D → VA") within ``group``."""

    group: str
    label: str
    comparison: Comparison
    paper: float | None = None  # the paper's Δ in %, where it reports one
    muted: bool = False  # drawn in grey: e.g. a table whose baseline fails its learning gate

    @property
    def change(self) -> float:
        return self.comparison.stats.change()

    @property
    def interval(self) -> tuple[float, float]:
        c = self.comparison.stats
        return c.change(c.ci_low), c.change(c.ci_high)

    @property
    def text(self) -> str:
        """The Δ cell as ``tables.md`` prints it, e.g. ``+2.4% [-1.9, +8.1]``."""
        return str(self.comparison)


def read_results(source: str | Path) -> list[dict[str, str]]:
    """A grid's ``results.csv`` rows (``source``: the file or the grid folder holding it)."""
    path = Path(source)
    if path.is_dir():
        path = path / "results.csv"
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def scores(rows: Sequence[Mapping[str, str]], method: str, *, encoder: str, train: str, test: str,
           metric: str = "abs_rel") -> dict[int, float]:
    """``{seed: metric}`` of one method on one (encoder, train → test), from results.csv rows."""
    found: dict[int, float] = {}
    for row in rows:
        if (row["method"], row["encoder"], row["train"], row["test"]) == (method, encoder, train, test) \
                and row.get(metric, "") != "" and not row.get("excluded"):  # flagged cells stay out
            seed = int(row["seed"])
            if seed in found:
                raise ValueError(f"two rows of {method!r} for {encoder}, {train} → {test}, seed {seed}")
            found[seed] = float(row[metric])
    return found


def forest_rows(rows: Sequence[Mapping[str, str]], treated: str, baseline: str, *, group: str = "",
                metric: str = "abs_rel", encoders: Sequence[str] | None = None,
                paper: Mapping[tuple[str, str], float] | None = None, muted: Sequence[str] = ("intra",),
                label_encoder: bool = False) -> list[ForestRow]:
    """One `ForestRow` per (encoder, train → test) that both methods ran, in the order of
    ``rows``: ``treated − baseline`` on ``metric``, paired by seed, as the grid's tables compute it.
    ``paper``: the paper's Δ (%) by (train, test); rows whose protocol is in ``muted`` are grey
    (by default the intra-dataset ones, whose learning gate fails in every archived grid)."""
    keys = list(dict.fromkeys((r["encoder"], r["train"], r["test"]) for r in rows
                              if encoders is None or r["encoder"] in encoders))
    protocols = {(r["encoder"], r["train"], r["test"]): r.get("protocol", "") for r in rows}
    out = []
    for encoder, train, test in keys:
        a = scores(rows, treated, encoder=encoder, train=train, test=test, metric=metric)
        b = scores(rows, baseline, encoder=encoder, train=train, test=test, metric=metric)
        if not (set(a) & set(b)):
            continue
        label = f"{_short(train)} → {_short(test)}" + (f", {encoder}" if label_encoder else "")
        out.append(ForestRow(group, label, compare_methods(a, b, metric),
                             None if paper is None else paper.get((train, test)),
                             protocols[(encoder, train, test)] in muted))
    return out


def forest_figure(panels: Sequence[ForestRow] | Mapping[str, Sequence[ForestRow]], *,
                  xlabel: str = "Δ AbsRel, % of the baseline (lower is better)",
                  width: float = 12.0, row_height: float = 0.165) -> Figure:
    """A forest plot: per row the mean paired Δ (dot), its 95 % paired-t interval (bar), the
    value as text, and the paper's Δ (red diamond) where the row has one. ``panels``: rows, or
    ``{panel title: rows}`` drawn side by side on shared rows (matched by group and label, in
    the first panel's order; a row missing from a panel is left empty there)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    named = dict(panels) if isinstance(panels, Mapping) else {"": list(panels)}
    first = next(iter(named.values()))
    layout: list[tuple[str, str | tuple[str, str]]] = []  # ("group", name) or ("row", (group, label))
    for row in first:
        if row.group and ("group", row.group) not in layout:
            layout.append(("group", row.group))
        layout.append(("row", (row.group, row.label)))
    height = row_height * (len(layout) + 2.2)
    figure = Figure(figsize=(width, height), layout="constrained")
    axes = figure.subplots(1, len(named), sharey=True, squeeze=False)[0]
    y = {value: -i for i, (kind, value) in enumerate(layout)}
    ink, grey, red = "#1f4e79", "#9a9a9a", "#c0392b"
    for ax, (title, rows) in zip(axes, named.items(), strict=True):
        for row in rows:
            yy = y[(row.group, row.label)]
            color = grey if row.muted else ink
            low, high = row.interval
            ax.plot([low, high], [yy, yy], color=color, linewidth=1.6, solid_capstyle="butt")
            ax.plot([row.change], [yy], "o", color=color, markersize=4.5)
            if row.paper is not None:
                ax.plot([row.paper], [yy], "D", color=red, markersize=4.5)
        values = [v for row in rows for v in (*row.interval, row.change, row.paper) if v is not None
                  and math.isfinite(v)]
        low, high = min([0.0, *values]), max([0.0, *values])
        span = high - low or 1.0
        ax.set_xlim(low - 0.04 * span, high + 0.42 * span)  # room for the values on the right
        for row in rows:  # the Δ cell as the tables print it, right of the data
            ax.text(high + 0.05 * span, y[(row.group, row.label)], row.text.replace("-", "−"), va="center",
                    fontsize=7.5, color=grey if row.muted else "black", family="DejaVu Sans Mono")
        ax.axvline(0.0, color="black", linewidth=0.8)
        ax.grid(axis="x", color="#e4e4e4", linewidth=0.6)
        ax.set_axisbelow(True)
        for name, value in y.items():
            if isinstance(name, str):
                ax.axhspan(value - 0.5, value + 0.5, color="#f2f2f2", linewidth=0)
        ax.set_title(title, fontsize=9.5, loc="left")
        ax.set_xlabel(xlabel, fontsize=8.5)
        ax.tick_params(labelsize=8)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    axes[0].set_yticks(list(y.values()), [value if isinstance(value, str) else value[1] for value in y])
    for label, (kind, _) in zip(axes[0].get_yticklabels(), layout, strict=True):
        if kind == "group":
            label.set_fontweight("bold")
    axes[0].set_ylim(min(y.values()) - 0.7, 0.7)
    handles = [Line2D([], [], color=ink, marker="o", markersize=4.5, linewidth=1.6,
                      label="ours: mean paired Δ over the seeds, 95 % paired-t interval"),
               Line2D([], [], color=grey, marker="o", markersize=4.5, linewidth=1.6,
                      label="intra-dataset: the learning gate fails, not evidence"),
               Line2D([], [], color=red, marker="D", markersize=4.5, linewidth=0, label="the paper's Δ")]
    drawn = [row for rows in named.values() for row in rows]
    shown = (True, any(r.muted for r in drawn), any(r.paper is not None for r in drawn))
    handles = [handle for handle, show in zip(handles, shown, strict=True) if show]
    figure.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8, frameon=False)
    return figure


def results_rows(grids: str | Path) -> dict[str, list[ForestRow]]:
    """docs/results.md's comparisons from the archived grids under ``grids`` (docs/grids): per
    panel (against DSL; against the compute-matched DSL) Table 1's meta-only and Tables 2-3's
    +Meta from random initialisation (ResNet-18, ResNet-34) and from the ImageNet stand-in."""
    root = Path(grids)
    table1 = read_results(root / "bench_table1")
    tables23 = read_results(root / "bench_tables23")
    standin = read_results(root / "bench_tables23_standin")
    paper = {name: {key: paper_change(*values) for key, values in table.items()}
             for name, table in PAPER_ABS_REL.items()}
    groups = [("Table 1: meta-only, ResNet-18", table1, "meta_only", None, paper["table1"]),
              ("Tables 2–3: +Meta, ResNet-18", tables23, "meta_init", ["resnet18"], paper["tables23"]),
              ("Tables 2–3: +Meta, ResNet-34", tables23, "meta_init", ["resnet34"], paper["tables23"]),
              ("Tables 2–3: +Meta, ResNet-18 from the stand-in", standin, "meta_init", None, paper["tables23"])]
    panels: dict[str, list[ForestRow]] = {}
    for title, baseline, with_paper in (("against DSL (the paper's comparison)", "dsl", True),
                                        ("against DSL given the same compute", "dsl_matched", False)):
        panels[title] = [row for group, rows, treated, encoders, table in groups
                         for row in forest_rows(rows, treated, baseline, group=group, encoders=encoders,
                                                paper=table if with_paper else None)]
    return panels


def results_figure(grids: str | Path) -> Figure:
    """The forest plot at the top of docs/results.md, from the archived grids under ``grids``."""
    return forest_figure(results_rows(grids))
