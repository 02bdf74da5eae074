"""The driver: run a grid's unfinished cells on a backend, then collect the outputs."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml

from ..recipes.config import ConfigError
from .backends import CellCommand, CellOutcome, LocalBackend, RayBackend, cell_command
from .collect import cell_finished, cell_folder, holds_cell, write_results_csv
from .grid_report import write_report
from .schema import Grid
from .status import write_grid_copy, write_status
from .tables import write_tables

__all__ = ["AblationResult", "MAX_EXIT_STATUS", "run_grid", "collect"]

logger = logging.getLogger(__name__)
MAX_EXIT_STATUS = 100
"""The largest exit status of `depth-recipes ablate`: the number of failed cells, capped here."""


@dataclass
class AblationResult:
    """What `run_grid` did: the grid's folder and every cell's `CellOutcome`; `failed` lists the failed
    cells, and `exit_status` is their number, capped at `MAX_EXIT_STATUS`.
    """
    out: Path
    outcomes: list[CellOutcome]

    @property
    def failed(self) -> list[CellOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def exit_status(self) -> int:
        return min(len(self.failed), MAX_EXIT_STATUS)


def collect(grid: Grid, out: str | os.PathLike, *, report_html: bool = True) -> list[Path]:
    """Write results.csv, tables.md (and report.html) from the finished cells under ``out``."""
    out = Path(out)
    paths = [write_results_csv(grid, out), write_tables(grid, out)]
    if report_html:
        paths.append(write_report(grid, out))
    return paths


OUTPUTS = ("results.csv", "tables.md", "report.html", "grid.yaml")


def keep_previous_outputs(grid: Grid, out: Path) -> Path | None:
    """Move the outputs of the grid last run in ``out`` to ``out/previous/N`` if ``grid`` differs
    from it (an edited grid would otherwise rewrite them from fewer cells); the folder, or None."""
    saved = out / "grid.yaml"
    if not saved.is_file():
        return None
    try:
        previous = yaml.safe_load(saved.read_text())
    except yaml.YAMLError:
        previous = None
    if previous == json.loads(json.dumps(dict(grid.source), default=str)) or previous == dict(grid.source):
        return None
    number = 1 + max((int(p.name) for p in (out / "previous").glob("*") if p.name.isdigit()), default=0)
    kept = out / "previous" / str(number)
    kept.mkdir(parents=True)
    for name in OUTPUTS:
        if (out / name).is_file():
            os.replace(out / name, kept / name)
    return kept


def run_grid(grid: Grid, out: str | os.PathLike, *, workers: int = 1, backend: str = "local",
             ray_address: str | None = None, threads: int | None = None, gpus_per_cell: float = 0.0,
             log: Callable[[str], None] | None = None, report_html: bool = True, outputs: bool = True,
             command: CellCommand = cell_command) -> AblationResult:
    """Run the grid's unfinished cells, then collect every finished one into the outputs.

    ``log`` receives the progress lines (default: this module's logger, at INFO); ``outputs=False``
    writes status.json only (the caller renders its own tables); ``command`` builds a cell's
    command line from its spec (``python -m depth_recipes.ablate.cell SPEC``).
    """
    if backend == "local":
        runner = LocalBackend(workers, threads, command=command)
    elif backend == "ray":
        runner = RayBackend(ray_address, threads, gpus_per_cell, command=command)
    else:
        raise ConfigError(f"Invalid --backend: {backend!r} (valid: local, ray)")
    say = log or logger.info
    out = Path(out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    kept = keep_previous_outputs(grid, out) if outputs else None
    if kept is not None:
        say(f"ablate {grid.name}: the grid differs from the one last run here; its outputs and grid.yaml are kept "
            f"in {kept} (`depth-recipes ablate {kept / 'grid.yaml'} --out {out} --collect` rebuilds them here)")
    write_grid_copy(grid, out)
    finished = [c for c in grid.cells if cell_finished(out, c)]
    done = [c for c in finished if holds_cell(c, out)]
    todo = [c for c in grid.cells if c not in finished]
    outcomes = [CellOutcome(c.name, "skipped", log=str(cell_folder(out, c).path / "log.txt")) for c in done]
    outcomes += [CellOutcome(c.name, "failed", log=str(cell_folder(out, c).path / "log.txt"), message=(
        f"{cell_folder(out, c).path} is finished with another config (was the grid edited?); use a new --out "
        "or give the changed method a new id")) for c in finished if c not in done]
    say(f"ablate {grid.name}: {len(grid.cells)} cells, {len(done)} finished, {len(todo)} to run on "
        f"{runner.describe()}")
    new: list[CellOutcome] = []

    def report(outcome: CellOutcome) -> None:
        new.append(outcome)
        position = f"[{len(done) + len(new):>3}/{len(grid.cells)}]"
        if outcome.status == "finished":
            say(f"{position} finished {outcome.cell} in {outcome.wall_s:.0f} s")
        else:
            say(f"{position} FAILED {outcome.cell} ({outcome.message}); log: {outcome.log}")
        write_status(out, outcomes + new)
        if outputs:
            collect(grid, out, report_html=False)

    if todo:
        runner.run(todo, out, report)
    outcomes += new
    write_status(out, outcomes)
    if outputs:
        collect(grid, out, report_html=report_html)
    result = AblationResult(out, outcomes)
    if result.failed:
        say(f"{len(result.failed)} cell(s) failed:")
        for outcome in result.failed:
            say(f"  {outcome.cell}: {outcome.message} (log: {outcome.log})")
    if outputs:
        say(f"results: {out / 'results.csv'}; tables: {out / 'tables.md'}" + (
            f"; report: {out / 'report.html'}" if report_html else ""))
    return result
