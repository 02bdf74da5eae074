"""The main job (``make demo``): meta-initialization against DSL and a compute-matched DSL.

On the embedded synthetic presets, on a CPU in a few minutes: a ResNet-18 DepthNet at 64 × 64 is
trained on the low-variety ``synthetic/replica`` preset three ways,

* ``supervised`` (DSL),
* ``supervised`` for as many gradient steps and images as ``meta_init``'s two stages together
  (its meta stage takes L = 4 inner steps per batch, so its epochs count four times),
* ``meta_init`` (Algorithm 1: Reptile prior learning, then DSL),

and tested zero-shot on ``synthetic/va`` and ``synthetic/nyu`` (median scaling, 10 m cap). The
schedule is the paper's shortened (2 meta + 6 supervised epochs instead of 5 + 15) and its batch
(K = 8 instead of 50) so that it fits here; everything else is the paper preset. The three runs
are a one-seed grid (``depth_recipes.ablate``) whose cells live under ``OUT/cells/``.
"""

from __future__ import annotations

import json
from pathlib import Path

from .ablate import Grid, finished_results, parse_grid, run_grid
from .ablate.collect import cell_folder
from .ablate.report import depth_panels
from .files import atomic_write_text
from .recipes import Recipe
from .report import comparison_table, loss_curves_figure, write_html_report

__all__ = ["DEMO_OVERRIDES", "DemoError", "demo_grid", "demo_recipes", "run_demo"]


class DemoError(RuntimeError):
    """A run of the demo failed; the message names its log."""

DEMO_OVERRIDES = {
    "model.encoder": "resnet18",
    "data.train": "synthetic/replica",
    "data.test": ["synthetic/va", "synthetic/nyu"],
    "data.size": [64, 64],
    "data.options": {"synthetic/replica": {"views_per_environment": 16},  # 14 train rooms, 224 images
                     "synthetic/va": {"views_per_environment": 4},  # 30 rooms, 120 images
                     "synthetic/nyu": {"views_per_environment": 3}},  # 60 rooms, 180 images
    "meta.epochs": 2, "meta.batch_size": 8,
    "train.epochs": 6, "train.batch_size": 8,
    "checkpoint_every": 100,
}
DSL, MATCHED, META = "DSL", "DSL, compute-matched", "+Meta (meta_init)"
AXES = ("model.encoder", "data.train", "data.test", "seed")  # the grid's axes, not its overrides


def demo_grid(overrides: dict | None = None) -> Grid:
    """The demo as a grid: the three methods on one encoder, training set and seed."""
    common = {**DEMO_OVERRIDES, **(overrides or {})}
    return parse_grid({
        "name": "demo", "methods": [{"name": "supervised", "label": DSL},
                                    {"id": "supervised_matched", "label": MATCHED, "match": "meta_init"},
                                    {"name": "meta_init", "label": META}],
        "encoders": [common["model.encoder"]], "train": [common["data.train"]], "test": list(common["data.test"]),
        "seeds": [common.get("seed", 0)], "overrides": {k: v for k, v in common.items() if k not in AXES},
        "compare": [{"treated": "meta_init", "baselines": ["supervised", "supervised_matched"]}],
    }, "demo")


def demo_recipes(overrides: dict | None = None) -> dict[str, tuple[Recipe, str]]:
    """The three runs, by method label: (recipe, run folder under the demo folder)."""
    return {cell.method.label: (cell.recipe(), f"cells/{cell.name}") for cell in demo_grid(overrides).cells}


def _verdict(rows: dict, test: str, baseline: str) -> str:
    meta, base = rows[META][0], rows[baseline][0]
    better = sum((meta[k] > base[k]) if k.startswith("delta") else (meta[k] < base[k])
                 for k in ("mae", "abs_rel", "rmse", "delta1", "delta2", "delta3"))
    return f"{test}: +Meta beats {baseline} on {better} of 6 metrics"


def run_demo(out: str | Path = "runs/demo", *, overrides: dict | None = None, panels: int = 3) -> str:
    """Train (or resume) the three runs, write ``tables.md``, ``report.html`` and ``results.json``;
    the summary text. A run that fails raises :class:`DemoError` naming its log."""
    out = Path(out)
    grid = demo_grid(overrides)
    outcome = run_grid(grid, out, outputs=False)
    if outcome.failed:
        failed = outcome.failed[0]
        raise DemoError(f"demo run {failed.cell} failed: {failed.message} (log: {failed.log})")
    cells = {cell.method.label: cell for cell in grid.cells}
    results = {cell.method.label: result for cell, result in finished_results(grid, out)}
    config = cells[META].recipe().config
    tables, verdicts = [], []
    for test in config.data.test:
        rows = {label: [results[label][test]] for label in cells}
        tables.append((f"{config.data.train} → {test} (zero-shot: median scaling, 10 m cap)",
                       comparison_table(rows, META, [DSL, MATCHED])))
        verdicts += [_verdict(rows, test, DSL), _verdict(rows, test, MATCHED)]
    header = (f"{config.model.encoder} at {config.data.size[0]}×{config.data.size[1]}, trained on "
              f"{config.data.train}, seed {config.seed}, one run per method (no spread: see docs/results.md)")
    summary = "\n\n".join([header, *(f"### {heading}\n\n{table.to_markdown()}" for heading, table in tables),
                           "\n".join(verdicts)])
    atomic_write_text(out / "tables.md", summary + "\n")

    curves = {label: cell_folder(out, cell).read_metrics() for label, cell in cells.items()}
    figure, _ = depth_panels(cells, out, config.data.test[0], panels)
    write_html_report(out / "report.html", "reptile-opt demo: meta-initialization vs DSL", [
        ("Setup", header, None),
        *[(f"Table {i + 1}", "", table) for i, (_, table) in enumerate(tables)],
        ("Verdict", "; ".join(verdicts), None),
        ("Training loss", "meta stage: mean loss of the L inner steps per meta-iteration; DSL and the compute-matched "
         "DSL share seed and data order, so their curves coincide until DSL ends", loss_curves_figure(curves)),
        (f"Depth on {config.data.test[0]}", "predictions median-scaled as the zero-shot protocol scores them", figure),
    ])
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    return summary
