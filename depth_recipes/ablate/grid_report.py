"""``report.html`` of a grid: its tables, loss curves, MAML against Reptile, depth panels."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..metrics import median_scaled
from ..protocols import predict, protocol_for
from ..reporting import depth_panels_figure, loss_curves_figure, meta_curves_figure, write_html_report
from ..training import build_model, create_test_dataset, load_weights, run_weights
from .collect import GridState, cell_folder, grid_state
from .forest import forest_figure, forest_rows, read_results
from .schema import TREATED_RECIPES, Cell, Grid
from .status import read_status
from .tables import COMPARISON_NOTE, grid_tables, table_captions

__all__ = ["depth_panels", "write_report"]


def depth_panels(cells: Mapping[str, Cell], out: Path, test: str, count: int):
    """A depth-panels figure of ``count`` images of ``test``: each labelled cell's prediction,
    median-scaled where the (train, test) protocol scores it so; and the caption's word for it."""
    first = next(iter(cells.values()))
    config = first.recipe().config
    protocol = protocol_for(first.train, test)
    test_set = create_test_dataset(config, test)
    count = min(count, len(test_set))
    items = [test_set[i * (len(test_set) // count)] for i in range(count)]
    images, gts, valid = (torch.stack([item[k] for item in items]) for k in ("image", "depth", "valid"))
    predictions = {}
    for label, cell in cells.items():
        cell_config = cell.recipe().config
        model = load_weights(build_model(cell_config), run_weights(cell_folder(out, cell).path))
        prediction = predict(model, images, tuple(cell_config.data.size))
        if protocol.median_scale:
            prediction = median_scaled(prediction, gts, valid, cap=protocol.cap)
        predictions[label.replace(", ", ",\n")] = prediction
    shown = "median-scaled, as the zero-shot protocol scores them" if protocol.median_scale else "raw"
    return depth_panels_figure(images, gts, valid, predictions, cap=protocol.cap), shown


def _forest(grid: Grid, out: Path):
    """The forest plot of the grid's comparisons from its results.csv (None: nothing to compare)."""
    if not grid.comparisons or not (out / "results.csv").is_file():
        return None
    rows = read_results(out)
    several = len({c.encoder for c in grid.cells}) > 1
    panel = [row for treated, baseline in grid.comparisons
             for row in forest_rows(rows, treated, baseline, label_encoder=several,
                                    group=f"{grid.method(treated).label} vs {grid.method(baseline).label}")]
    return forest_figure(panel) if panel else None


def write_report(grid: Grid, out: Path, state: GridState | None = None) -> Path:
    """``report.html``: tables, loss curves per (encoder, train), MAML vs Reptile, depth panels; the
    failed, damaged and flagged cells named."""
    state = state or grid_state(grid, out)
    results = state.finished
    finished = {c.name for c, _ in results}
    damaged = {c.name: problem for c, problem in state.damaged}
    failed = [f"{s['cell']}: {s['message']} (log {s['log']})" for name, s in read_status(out).items()
              if s.get("status") == "failed" and name not in finished and name not in damaged]
    failed += [f"{name}: {problem}" for name, problem in damaged.items()]
    sections: list[tuple[Any, ...]] = [
        ("Grid", f"{grid.description} {len(finished)} of {len(grid.cells)} cells finished; methods: "
                 f"{', '.join(m.label for m in grid.methods)}; test sets: {', '.join(grid.test)}.", None)]
    if failed:
        sections.append(("Failed cells", "; ".join(failed), None))
    if state.flagged:
        sections.append(("Flagged cells", "Finished, but kept out of the tables and plots: " + "; ".join(
            f"{cell.name}: {flag}" for cell, _, flag in state.flagged) + ".", None))
    if state.skipped:
        sections.append(("Skipped updates", "Finished and in the tables, but some updates were skipped for non-finite "
                         "values: " + "; ".join(f"{cell.name}: {100 * share:.3g} %" for cell, share in state.skipped)
                         + ".", None))
    forest = _forest(grid, out)
    if forest is not None:
        sections.append(("Effects", "Each comparison's paired Δ AbsRel with its 95 % paired-t interval, per train → "
                         f"test pair (grey: intra-dataset). {COMPARISON_NOTE}.", forest))
    for number, entry in enumerate(grid_tables(grid, out, state=state)):
        absolute, change = table_captions(entry, 2 * number + 1)
        sections.append((entry.heading, absolute.replace("**", ""), entry.table))
        if entry.deltas.rows:
            sections.append((f"{entry.heading.split(' (')[0]}: Δ", change.replace("**", ""), entry.deltas,
                             entry.summary))
    groups = list(dict.fromkeys((c.encoder, c.train) for c, _ in results))
    # One cell per method and group: the lowest seed's (cells are ordered seeds first).
    firsts = {group: {} for group in groups}
    for cell, _ in results:
        firsts[(cell.encoder, cell.train)].setdefault(cell.method.label, cell)
    for (encoder, train), cells in firsts.items():
        curves = {label: cell_folder(out, cell).read_metrics() for label, cell in cells.items()}
        sections.append((f"Training loss: {encoder} on {train}", "one seed per method (the lowest); meta stage: "
                         "mean loss of the L inner steps per meta-iteration", loss_curves_figure(curves)))
    if any(m.recipe == "maml" for m in grid.methods) and any(m.recipe in TREATED_RECIPES for m in grid.methods):
        for encoder, train in groups:
            meta_curves = {m.label: [cell_folder(out, c).read_metrics() for c, _ in results
                                     if c.method.id == m.id and (c.encoder, c.train) == (encoder, train)]
                           for m in grid.methods if m.recipe in ("maml", *TREATED_RECIPES)}
            meta_curves = {k: v for k, v in meta_curves.items() if v}
            if meta_curves:
                sections.append((f"MAML vs Reptile (Fig. 4): {encoder} on {train}",
                                 "loss_first: the meta weights' loss on each new batch before the inner steps; "
                                 "loss_last: after them (Reptile: the same batch; first-order MAML: its support half)",
                                 meta_curves_figure(meta_curves, ("loss_first", "loss_last"))))
    if grid.panels >= 1:
        for (encoder, train), cells in firsts.items():
            cells = {label: c for label, c in cells.items() if cell_folder(out, c).weights.is_file()}
            if not cells:  # an archived grid keeps no weights
                continue
            for test in grid.test:
                figure, shown = depth_panels(cells, out, test, grid.panels)
                sections.append((f"Depth on {test}: {encoder} trained on {train}",
                                 f"one seed per method (the lowest); predictions {shown}; depth and |error| in "
                                 "metres", figure))
    return write_html_report(out / "report.html", f"Ablation: {grid.name}", sections)
