"""The main job (``make demo``): meta-initialization against DSL and a compute-matched DSL.

On the embedded synthetic presets, on a CPU in a few minutes: a ResNet-18 DepthNet from random
initialisation is trained by the benchmark protocol (``preset=bench``, on half its training
images: 1,024 renders of 128 HM3D-stand-in rooms at 48 × 48) three ways,

* ``supervised`` (DSL: AdamW 1e-3, cosine),
* ``supervised`` for as many gradient steps and images as ``meta_init``'s two stages together
  (its meta stage takes L = 4 inner steps per batch, so its epoch counts four times),
* ``meta_init`` (Algorithm 1: one epoch of Reptile at the piloted α, then the same DSL),

and tested zero-shot on ``synthetic/va``, ``synthetic/nyu`` and ``synthetic/replica`` (median
scaling, 10 m cap), beside a constant prediction. The three runs are a one-seed grid
(``depth_recipes.ablate``) whose cells live under ``OUT/cells/``, all three at once.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

from .ablate import Grid, ablation_table, delta_table, finished_results, parse_grid, run_grid
from .ablate.collect import cell_folder
from .ablate.grid_report import depth_panels
from .files import atomic_write_text
from .gates import constant_scores
from .protocols import protocol_for
from .recipes import Recipe
from .reporting import loss_curves_figure, write_html_report
from .training import create_test_dataset

__all__ = ["DEMO_OVERRIDES", "DemoError", "demo_grid", "demo_recipes", "run_demo"]


class DemoError(RuntimeError):
    """A run of the demo failed; the message names its log."""

# The benchmark protocol (preset=bench) on half its training images and half its test images,
# so that the three runs fit in a few minutes on two cores.
DEMO_OVERRIDES = {
    "preset": "bench",
    "model.encoder": "resnet18",
    "data.train": "synthetic/hm3d",
    "data.test": ["synthetic/va", "synthetic/nyu", "synthetic/replica"],
    "data.train_limit": 1024,
    "data.test_limit": 120,
    "checkpoint_every": 256,
}
"""The overrides of every demo run: the `bench` preset on fewer training and test images, with a ResNet-18."""
DEMO_GATE = 0.9  # every demo run's zero-shot AbsRel ≤ 0.9 × the constant prediction's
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


def _meta_activity(rows: list[dict]) -> tuple[float, float, int]:
    """Median inner-loop loss drop and exploration distance ‖θᴸ − θ⁰‖ over the meta-iterations."""
    meta = [r for r in rows if r.get("stage") == "meta" and r.get("loss_drop") is not None]
    if not meta:
        return math.nan, math.nan, 0
    return (statistics.median(r["loss_drop"] for r in meta), statistics.median(r["explore_distance"] for r in meta),
            len(meta))


def _gate_line(results: dict, constants: dict, zero_shot: list[str]) -> str:
    ratios = {(label, test): results[label][test]["abs_rel"] / constants[test]["abs_rel"]
              for label in results for test in zero_shot}
    # Three decimals: a ratio of 0.904 must not print as a failing "0.90×".
    failed = [f"{label} on {test} ({ratio:.3f}×)" for (label, test), ratio in ratios.items() if ratio > DEMO_GATE]
    worst = max(ratios.values())
    if failed:
        return (f"Learning gate FAILED: zero-shot AbsRel above {DEMO_GATE}× the constant prediction's for "
                f"{', '.join(failed)}; those runs have not learned enough depth for their comparison to mean much.")
    return (f"Learning gate passed: every run's zero-shot AbsRel is ≤ {DEMO_GATE}× the constant prediction's "
            f"(worst {worst:.2f}×), so the runs learned depth beyond a global scale.")


def _verdict(results: dict, zero_shot: list[str]) -> str:
    def change(label: str, test: str) -> float:
        base = results[label][test]["abs_rel"]
        return 100 * (results[META][test]["abs_rel"] - base) / base

    matched = ", ".join(f"{change(MATCHED, t):+.1f} %" for t in zero_shot)
    plain = ", ".join(f"{change(DSL, t):+.1f} %" for t in zero_shot)
    wins = sum(change(MATCHED, t) < 0 for t in zero_shot)
    return (f"Against the compute-matched DSL, +Meta changes zero-shot AbsRel by {matched} on "
            f"{', '.join(zero_shot)} (against plain DSL: {plain}); it is better on {wins} of {len(zero_shot)}. "
            "One seed per method gives no interval: differences of a few percent are within what another seed "
            "moves, so read this as the pipeline at work and take the evidence from the paired-seed grids (5–6 seeds) "
            "in docs/results.md.")


def run_demo(out: str | Path = "runs/demo", *, overrides: dict | None = None, panels: int = 3,
             workers: int = 3) -> str:
    """Train (or resume) the three runs (``workers`` at a time, one thread each), write
    ``tables.md``, ``report.html`` and ``results.json``; the summary text. A run that fails raises
    `DemoError` naming its log."""
    out = Path(out)
    grid = demo_grid(overrides)
    # All three at once, even on two cores: two at a time leaves one core idle while the third
    # run (DSL, the shortest) waits, and the wall time is then DSL + matched DSL in sequence.
    outcome = run_grid(grid, out, workers=workers, threads=1, outputs=False)
    if outcome.failed:
        failed = outcome.failed[0]
        raise DemoError(f"demo run {failed.cell} failed: {failed.message} (log: {failed.log})")
    cells = {cell.method.label: cell for cell in grid.cells}
    results = {cell.method.label: result for cell, result in finished_results(grid, out)}
    config = cells[META].recipe().config
    constants = constant_scores(config)
    zero_shot = [t for t in config.data.test if protocol_for(config.data.train, t).median_scale]
    tables = []
    for test in config.data.test:
        rows = {label: {config.seed: results[label][test]} for label in cells}
        table, deltas = ablation_table(rows, [(META, DSL), (META, MATCHED)], constant=constants[test])
        kind = "zero-shot: median scaling, 10 m cap" if test in zero_shot else "intra-dataset: no scaling"
        tables.append((f"{config.data.train} → {test} ({kind}, {len(create_test_dataset(config, test))} images)",
                       table, delta_table(deltas)))
    drop, distance, iterations = _meta_activity(cell_folder(out, cells[META]).read_metrics())
    activity = (f"The meta stage acted: over its {iterations} meta-iterations the L = {config.meta.inner_steps} "
                f"inner steps (α = {config.meta.inner_lr:g}) lowered the batch loss by {100 * drop:.1f} % in the "
                f"median one and moved the weights by ‖θᴸ − θ⁰‖ = {distance:.3f} (median).")
    machines, host = cell_folder(out, cells[META]).read_machines(), ""
    if machines:  # a seed repeats bit for bit on one kind of host only: name it
        cpu, threads = machines[-1]["cpu"], machines[-1]["threads"]
        host = f" on {cpu}, {threads} thread{'s' * (threads != 1)} per run"
    model = config.model.factory or config.model.encoder + (" + DPT" if config.model.decoder == "dpt" else "")
    header = (f"{model} at {config.data.size[0]}×{config.data.size[1]} from random initialisation, "
              f"trained on {config.data.train} ({config.data.train_limit} images) by the benchmark protocol "
              f"(preset=bench, half its data), seed {config.seed}, one run per method{host}. Errors (MAE, AbsRel, "
              "RMSE, in metres where they have units): lower is better; δ (%): higher is better; Δ: +Meta's "
              "change against the row named, in % of it (δ: in percentage points).")
    verdict = _verdict(results, zero_shot)
    gate = _gate_line(results, constants, zero_shot)
    summary = "\n\n".join([header, *(f"### {heading}\n\n{table.to_markdown()}\n\n{change.to_markdown()}"
                                      for heading, table, change in tables),
                           gate, activity, f"**Verdict**: {verdict}"])
    atomic_write_text(out / "tables.md", summary + "\n")

    curves = {label: cell_folder(out, cell).read_metrics() for label, cell in cells.items()}
    panel_sections = []
    for test in config.data.test:
        figure, shown = depth_panels(cells, out, test, panels)
        panel_sections.append((f"Depth on {test}", f"predictions {shown}; depth and |error| in metres", figure))
    write_html_report(out / "report.html", "reptile-opt demo: meta-initialization vs DSL", [
        ("Setup", header, None),
        ("Verdict", f"{verdict} {gate} {activity}", None),
        *[section for heading, table, change in tables for section in (
            (heading, "one run per method; ↓/↑: lower/higher is better", table),
            (f"{heading.split(' (')[0]}: Δ", "+Meta's change against each row, in % of it (δ: percentage points); "
             "a single seed has no interval", change))],
        ("Training loss", "meta stage: mean loss of the L inner steps per meta-iteration; DSL and the compute-matched "
         "DSL share seed and data order, so their curves start together and part as DSL's shorter cosine "
         "schedule decays sooner (dashed: the later-drawn run)",
         loss_curves_figure(curves)),
        *panel_sections,
    ])
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    return summary
