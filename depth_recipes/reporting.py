"""Tables in the paper's layout, loss curves and depth panels, and a self-contained HTML report.

A `Table` is the one table model: built once from values, rendered to Markdown
(``tables.md``, the terminal) and to HTML (``report.html``) without re-parsing, so a label may
hold any character. Figures are built on matplotlib's object API (``matplotlib.figure.Figure``):
the user's pyplot backend and open figures are never touched.
"""

from __future__ import annotations

import base64
import html
import io
import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .files import atomic_write_text

__all__ = ["Table", "TABLE_METRICS", "ERROR_VARIANCE", "delta_header", "format_values", "metrics_table",
           "comparison_table",
           "change_percent", "loss_curves_figure", "depth_panels_figure", "meta_curves_figure", "write_html_report"]

# (key, header, scale): the paper's columns, δ in %.
TABLE_METRICS = (("mae", "MAE (m) ↓", 1.0), ("abs_rel", "AbsRel ↓", 1.0), ("rmse", "RMSE (m) ↓", 1.0),
                 ("delta1", "δ1 (%) ↑", 100.0), ("delta2", "δ2 (%) ↑", 100.0), ("delta3", "δ3 (%) ↑", 100.0))
"""The paper's table columns as (metric key, header, scale): errors in metres, δ in %; ↓/↑: which way is better."""
ERROR_VARIANCE = ("error_var", "Var|e| (m²) ↓", 1.0)  # the supplement's Var|pred − gt|
"""The supplement's error-variance column (Var|pred − gt|), as (key, header, scale)."""


def delta_header(key: str, header: str) -> str:
    """The header of a metric's Δ column: ``ΔAbsRel (%) ↓`` (in % of the baseline), ``Δδ1 (pp) ↑``
    (δ: in percentage points)."""
    name = header.split(" (")[0].rstrip(" ↓↑")
    return f"Δ{name} (pp) ↑" if key.startswith("delta") else f"Δ{name} (%) ↓"


@dataclass
class Table:
    """Rows of text cells under a header; the first column left-aligned, the others right."""

    header: list[str]
    rows: list[list[str]] = field(default_factory=list)

    def add(self, *cells: object) -> None:
        if len(cells) != len(self.header):
            raise ValueError(f"A row of {len(cells)} cells for a table of {len(self.header)} columns")
        self.rows.append([str(c) for c in cells])

    def to_markdown(self) -> str:
        def line(cells: Sequence[str]) -> str:
            return "| " + " | ".join(c.replace("|", "\\|").replace("\n", " ") for c in cells) + " |"

        rule = "|---|" + "---:|" * (len(self.header) - 1)
        return "\n".join([line(self.header), rule, *(line(row) for row in self.rows)])

    def to_html(self) -> str:
        def line(cells: Sequence[str], tag: str) -> str:
            return "<tr>" + "".join(f"<{tag}>{html.escape(c)}</{tag}>" for c in cells) + "</tr>"

        return "\n".join(["<table>" + line(self.header, "th"), *(line(r, "td") for r in self.rows)]) + "</table>"

    def __str__(self) -> str:
        return self.to_markdown()


def format_values(values: Sequence[float], scale: float) -> str:
    """One value, or mean ± std of several (δ columns in %, one decimal; the rest three)."""
    values = [v * scale for v in values]
    digits = 1 if scale == 100.0 else 3
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.mean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def change_percent(value: float, baseline: float) -> float:
    """(value − baseline) / baseline in %, as the paper reports +Meta's change."""
    return math.nan if baseline == 0 else 100.0 * (value - baseline) / baseline


def metrics_table(rows: Mapping[str, Sequence[Mapping[str, float]]]) -> Table:
    """One row per method, each a list of metric dicts (one per seed)."""
    table = Table(["method", *(h for _, h, _ in TABLE_METRICS)])
    for method, runs in rows.items():
        table.add(method, *(format_values([r[k] for r in runs], s) for k, _, s in TABLE_METRICS))
    return table


def comparison_table(rows: Mapping[str, Sequence[Mapping[str, float]]], treated: str,
                     baselines: Sequence[str]) -> Table:
    """``metrics_table`` plus one row per baseline: the treated method's change against it, in %."""
    table = metrics_table(rows)
    mean = {m: {k: statistics.mean(r[k] for r in runs) for k, _, _ in TABLE_METRICS} for m, runs in rows.items()}
    for base in baselines:
        table.add(f"{treated} vs {base}, Δ%",
                  *(f"{change_percent(mean[treated][k], mean[base][k]):+.1f}%" for k, _, _ in TABLE_METRICS))
    return table


def _figure(rows: int, columns: int, figsize: tuple[float, float]):
    from matplotlib.figure import Figure  # matplotlib (the plot extra too) loads when a figure is drawn

    figure = Figure(figsize=figsize)
    return figure, figure.subplots(rows, columns, squeeze=False)


def _png(figure) -> str:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


# Line styles cycle with the colours, so that curves which overlap (DSL beside its compute-matched
# twin: same seed and data order, schedules that part slowly) stay distinguishable.
LINE_STYLES = ("-", "--", ":", "-.")


def _log_axis(ax) -> None:
    """Readable ticks on a log y axis: plain numbers at 1-2-5 steps, no 10^x labels."""
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    formatter = ScalarFormatter()
    formatter.set_scientific(False)
    ax.yaxis.set_major_formatter(formatter)
    ax.yaxis.set_minor_locator(LogLocator(base=10, subs="auto"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="major", alpha=0.3)


def loss_curves_figure(curves: Mapping[str, Sequence[Mapping]]):
    """One panel per stage; each run's training loss against its step in that stage."""
    stages = sorted({row["stage"] for rows in curves.values() for row in rows if "loss" in row})
    figure, axes = _figure(1, max(len(stages), 1), (5 * max(len(stages), 1), 3.2))
    for ax, stage in zip(axes[0], stages, strict=False):  # no stage at all: one empty panel
        for index, (label, rows) in enumerate(curves.items()):
            points = [(r["step"], r["loss"]) for r in rows if r["stage"] == stage and "loss" in r]
            if points:
                steps, losses = zip(*points, strict=True)
                ax.plot(steps, losses, label=label, linewidth=1.2, linestyle=LINE_STYLES[index % len(LINE_STYLES)])
        ax.set(title=f"{stage} stage", xlabel="optimizer step", ylabel="training loss (L2, m²)")
        _log_axis(ax)
        ax.legend(fontsize=7)
    return figure


def depth_panels_figure(images: torch.Tensor, gts: torch.Tensor, valid: torch.Tensor,
                        predictions: Mapping[str, torch.Tensor], cap: float = 10.0):
    """Rows: test images; columns: image, ground truth, then each method's prediction and |error|.

    Depth panels of a row share one colour scale and its error panels another; each scale has a
    colour bar in metres at the row's end (invalid ground truth is blank).
    """
    columns = ["image", "ground truth"] + [c for m in predictions for c in (m, f"|error| {m}")]
    n = images.shape[0]
    figure, axes = _figure(n, len(columns) + 2, (1.7 * len(columns) + 1.4, 1.8 * n))
    for i in range(n):
        mask = valid[i, 0].bool()
        vmax = float(gts[i, 0][mask].max()) if mask.any() else cap
        depth_style, error_style = dict(cmap="magma_r", vmin=0, vmax=vmax), dict(cmap="viridis", vmin=0, vmax=vmax / 4)
        panels = [(images[i].permute(1, 2, 0).clamp(0, 1), {}),
                  (torch.where(mask, gts[i, 0], torch.nan), depth_style)]
        for pred in predictions.values():
            panels.append((pred[i, 0], depth_style))
            panels.append((torch.where(mask, (pred[i, 0] - gts[i, 0]).abs(), torch.nan), error_style))
        shown = {}
        for ax, (panel, style), title in zip(axes[i], panels, columns, strict=False):
            shown[id(style)] = ax.imshow(panel.numpy(), **style)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(title, fontsize=7)
        for ax, style, label in ((axes[i][-2], depth_style, "depth (m)"), (axes[i][-1], error_style, "|error| (m)")):
            ax.set_axis_off()
            if id(style) in shown:
                figure.colorbar(shown[id(style)], ax=ax, fraction=0.9, label=label).ax.tick_params(labelsize=6)
    return figure


def meta_curves_figure(curves: Mapping[str, Sequence[Sequence[Mapping]]], keys: Sequence[str] = ("loss_first",)):
    """The paper's Fig. 4: meta-stage training loss per method, mean over seeds (band: min–max).

    ``curves``: {method: [metrics.jsonl rows of each seed]}; one panel per key of ``keys``
    (``loss_first``: the meta weights' loss on each new batch, before the inner steps).
    """
    figure, axes = _figure(1, len(keys), (5.5 * len(keys), 3.4))
    for ax, key in zip(axes[0], keys, strict=True):
        for label, runs in curves.items():
            series = [[r[key] for r in rows if r.get("stage") == "meta" and key in r] for rows in runs]
            n = min((len(s) for s in series), default=0)
            if n == 0:
                continue
            values = np.array([s[:n] for s in series])
            x = np.arange(1, n + 1)
            ax.plot(x, values.mean(0), label=f"{label} ({len(series)} seeds)", linewidth=1.2)
            ax.fill_between(x, values.min(0), values.max(0), alpha=0.2)
        ax.set(title=f"meta stage: {key}", xlabel="meta-iteration", ylabel="training loss (L2, m²)")
        _log_axis(ax)
        ax.legend(fontsize=7)
    return figure


def write_html_report(path: str | Path, title: str, sections: Sequence[tuple[Any, ...]]) -> Path:
    """A single HTML file, images inlined. ``sections``: (heading, text, content[, notes]), where
    content is a `Table`, a matplotlib figure, or None, and notes a list of sentences shown below it."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f3f3f3}"
             "td:first-child,th:first-child{text-align:left}</style>",
             f"</head><body><h1>{html.escape(title)}</h1>"]
    for heading, text, content, *notes in sections:
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        if text:
            parts.append(f"<p>{html.escape(text)}</p>")
        if isinstance(content, Table):
            parts.append(content.to_html())
        elif content is not None:
            parts.append(f"<img alt='{html.escape(heading)}' src='data:image/png;base64,{_png(content)}'>")
        if notes and notes[0]:
            parts.append("<ul>" + "".join(f"<li>{html.escape(note)}</li>" for note in notes[0]) + "</ul>")
    parts.append("</body></html>")
    return atomic_write_text(path, "\n".join(parts))
