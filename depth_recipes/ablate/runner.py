"""The driver: run a grid's unfinished cells on a backend, then collect the outputs."""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import yaml

from ..recipes.config import ConfigError
from ..training.run_folder import RunFolderError
from .backends import Backend, CellCommand, CellOutcome, LocalBackend, RayBackend, cell_command
from .collect import GridState, cell_folder, grid_state, write_results_csv
from .grid_report import write_report
from .schema import Grid, GridError
from .status import write_grid_copy, write_status
from .tables import write_tables

__all__ = ["AblationResult", "EXIT_CELLS_FAILED", "EXIT_UNREADABLE", "LOCK_NAME", "grid_lock", "run_grid", "collect"]

logger = logging.getLogger(__name__)
EXIT_CELLS_FAILED = 1
"""The exit status of `depth-recipes ablate` when a cell failed or was flagged (kept out of the tables)."""
EXIT_UNREADABLE = 2
"""The exit status of `depth-recipes ablate` for a grid it cannot read (and any other one-line error): nothing ran."""


@dataclass
class AblationResult:
    """What `run_grid` did: the grid's folder and every cell's `CellOutcome`; `failed` lists the failed
    cells, `flagged` the finished ones kept out of the tables, and `exit_status` is `EXIT_CELLS_FAILED`
    where there is either, else 0.
    """
    out: Path
    outcomes: list[CellOutcome]

    @property
    def failed(self) -> list[CellOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def flagged(self) -> list[CellOutcome]:
        return [o for o in self.outcomes if o.status == "flagged"]

    @property
    def exit_status(self) -> int:
        return EXIT_CELLS_FAILED if self.failed or self.flagged else 0


LOCK_NAME = ".ablate.lock"
"""The file in a grid's folder whose lock (flock) the driver holds: one `run_grid` or `collect` per folder."""


@contextlib.contextmanager
def grid_lock(out: Path) -> Iterator[None]:
    """Hold ``out``'s driver lock (`LOCK_NAME`) or refuse at once (RunFolderError, naming the
    holder): a second driver on the folder would start the cells the first one trains and rewrite
    its outputs under it. The file is removed when the lock is let go (an archived grid keeps none)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    while True:
        handle = open(path, "a+")  # noqa: SIM115 (held until the lock is let go)
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise RunFolderError(f"{out} is in use by another ablate ({holder}, lock {path}); wait for it to end or "
                                 "choose another --out") from None
        try:  # the file a driver that let go removed is not the lock any more: take the new one
            if os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        handle.close()
    try:
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}\n")
        handle.flush()
        yield
    finally:
        path.unlink(missing_ok=True)
        handle.close()  # lets go of the lock


def _names(cells: list, shown: int = 5) -> str:
    names = [getattr(c, "name", c) for c in cells]
    return ", ".join(names[:shown]) + (f" and {len(names) - shown} more" if len(names) > shown else "")


def _write_outputs(grid: Grid, out: Path, *, report_html: bool) -> list[Path]:
    state = grid_state(grid, out)
    paths = [write_results_csv(grid, out, state), write_tables(grid, out, state)]
    if report_html:
        paths.append(write_report(grid, out, state))
    return paths


def collect(grid: Grid, out: str | os.PathLike, *, report_html: bool = True,
            log: Callable[[str], None] | None = None) -> list[Path]:
    """Write results.csv, tables.md (and report.html) from the finished cells under ``out``.

    A grid other than the one last run there (``out/grid.yaml``) first moves that one's outputs to
    ``out/previous/N``, as `run_grid` does, and becomes the folder's grid.yaml; one none of whose cells
    is finished there while some of its cell folders hold another config is refused (GridError,
    naming them), the outputs left as they are. ``log`` receives the lines naming kept outputs and
    cells finished with another config (default: this module's logger, at INFO). It holds ``out``'s
    lock (`grid_lock`) as `run_grid` does."""
    out = Path(out)
    with grid_lock(out):
        return _collect(grid, out, report_html=report_html, say=log or logger.info)


def _collect(grid: Grid, out: Path, *, report_html: bool, say: Callable[[str], None]) -> list[Path]:
    state = grid_state(grid, out)
    if state.other_config and not (state.finished or state.flagged or state.damaged):
        raise GridError(f"Nothing to collect in {out}: none of its {len(grid.cells)} cells is finished there with the "
                        f"grid's config, and {len(state.other_config)} cell folder(s) hold another config "
                        f"({_names(state.other_config)}); the outputs are left as they are (collect with the grid "
                        f"last run there, {out / 'grid.yaml'}, or use another --out)")
    kept = keep_previous_outputs(grid, out)
    if kept is not None:
        say(f"ablate {grid.name}: the grid differs from the one last run here; its outputs and grid.yaml are kept "
            f"in {kept}")
    if kept is not None or not (out / "grid.yaml").is_file():
        write_grid_copy(grid, out)
    _say_other_config(grid, state, say)
    return _write_outputs(grid, out, report_html=report_html)


def _say_other_config(grid: Grid, state: GridState, say: Callable[[str], None]) -> None:
    if state.other_config:
        say(f"ablate {grid.name}: {len(state.other_config)} cell folder(s) hold a run of another config (was the grid "
            f"edited?), left out of the outputs: {_names(state.other_config, shown=20)}")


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
             command: CellCommand | None = None) -> AblationResult:
    """Run the grid's unfinished cells, then collect every finished one into the outputs.

    ``log`` receives the progress lines (default: this module's logger, at INFO); ``outputs=False``
    writes status.json only (the caller renders its own tables); ``command`` builds a cell's
    command line from its spec (default `cell_command`: ``python -m depth_recipes.ablate.cell SPEC``).
    A finished cell whose files do not read back (`collect.cell_problem`) fails alone, untouched;
    one that skipped more than `MAX_SKIPPED_SHARE` of its updates is flagged and kept out of the
    tables. The driver holds ``out``'s lock (`grid_lock`): a second one there is refused.
    """
    command = command or cell_command
    if backend == "local":
        runner = LocalBackend(workers, threads, command=command)
    elif backend == "ray":
        runner = RayBackend(ray_address, threads, gpus_per_cell, command=command)
    else:
        raise ConfigError(f"Invalid --backend: {backend!r} (valid: local, ray)")
    out = Path(out)
    with grid_lock(out):
        return _run_grid(grid, out, runner, say=log or logger.info, report_html=report_html, outputs=outputs)


def _run_grid(grid: Grid, out: Path, runner: Backend, *, say: Callable[[str], None],
              report_html: bool, outputs: bool) -> AblationResult:
    (out / "cells").mkdir(exist_ok=True)
    kept = keep_previous_outputs(grid, out) if outputs else None
    if kept is not None:
        say(f"ablate {grid.name}: the grid differs from the one last run here; its outputs and grid.yaml are kept "
            f"in {kept} (`depth-recipes ablate {kept / 'grid.yaml'} --out {out} --collect` rebuilds them here)")
    write_grid_copy(grid, out)
    state = grid_state(grid, out)
    done = [c for c, _ in state.finished]
    todo = state.missing

    def log_of(cell) -> str:
        return str(cell_folder(out, cell).path / "log.txt")

    outcomes = [CellOutcome(c.name, "skipped", log=log_of(c)) for c in done]
    outcomes += [CellOutcome(c.name, "flagged", log=log_of(c), message=flag) for c, _, flag in state.flagged]
    outcomes += [CellOutcome(c.name, "failed", log=log_of(c), message=problem) for c, problem in state.damaged]
    outcomes += [CellOutcome(c.name, "failed", log=log_of(c), message=(
        f"{cell_folder(out, c).path} is finished with another config (was the grid edited?); use a new --out "
        "or give the changed method a new id")) for c in state.other_config]
    unusable = len(state.flagged) + len(state.damaged)
    say(f"ablate {grid.name}: {len(grid.cells)} cells, {len(done)} finished, {len(todo)} to run on "
        f"{runner.describe()}" + (f" ({unusable} finished but flagged or damaged: see below)" if unusable else ""))
    new: list[CellOutcome] = []

    def report(outcome: CellOutcome) -> None:
        new.append(outcome)
        position = f"[{len(done) + len(new):>3}/{len(grid.cells)}]"
        if outcome.status == "finished":
            say(f"{position} finished {outcome.cell} in {outcome.wall_s:.0f} s")
        elif outcome.status == "flagged":
            say(f"{position} FLAGGED {outcome.cell} in {outcome.wall_s:.0f} s ({outcome.message})")
        else:
            say(f"{position} FAILED {outcome.cell} ({outcome.message}); log: {outcome.log}")
        write_status(out, outcomes + new)
        if outputs:
            _write_outputs(grid, out, report_html=False)

    if todo:
        runner.run(todo, out, report)
    outcomes += new
    write_status(out, outcomes)
    if outputs:
        _write_outputs(grid, out, report_html=report_html)
    result = AblationResult(out, outcomes)
    if result.failed:
        say(f"{len(result.failed)} cell(s) failed:")
        for outcome in result.failed:
            say(f"  {outcome.cell}: {outcome.message} (log: {outcome.log})")
    if result.flagged:
        say(f"{len(result.flagged)} cell(s) finished but are flagged, and kept out of the tables:")
        for outcome in result.flagged:
            say(f"  {outcome.cell}: {outcome.message}")
    if outputs:
        say(f"results: {out / 'results.csv'}; tables: {out / 'tables.md'}" + (
            f"; report: {out / 'report.html'}" if report_html else ""))
    return result
