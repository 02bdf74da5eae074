"""Collection: the finished cells of a grid, read from their run folders, and ``results.csv``."""

from __future__ import annotations

import csv
import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..files import atomic_write
from ..recipes import create_recipe
from ..recipes.config import ConfigError, config_to_yaml, load_config
from ..training.run_folder import MAX_SKIPPED_SHARE, SKIPPED_FIELD, RunFolder
from .schema import Cell, Grid

__all__ = ["RESULT_COLUMNS", "METRIC_COLUMNS", "EXTRA_COLUMNS", "cell_folder", "cell_finished", "holds_cell",
           "cell_problem", "skipped_share", "skipped_flag", "GridState", "grid_state", "finished_results",
           "write_results_csv", "ARCHIVED_FILES", "ARCHIVED_IF_PRESENT"]

# What a finished cell keeps when its grid is archived (committed to a repository, moved to another
# machine): enough to count it as finished and rebuild the tables and curves, without its weights;
# and, where the cell has it, the record of its hosts (cells trained before it existed have none).
ARCHIVED_FILES = ("config.yaml", "results.json", "metrics.jsonl")
"""The files of a cell folder an archived grid keeps: enough to count it finished and rebuild its tables and curves."""
ARCHIVED_IF_PRESENT = ("machine.jsonl",)
"""The files an archived cell keeps where it has them (the record of its hosts)."""

RESULT_COLUMNS = ("recipe", "encoder", "train", "test", "seed")
"""The key columns of `results.csv`: one row per (cell, test set)."""
METRIC_COLUMNS = ("mae", "abs_rel", "rmse", "delta1", "delta2", "delta3", "sq_rel", "rmse_log", "error_var",
                  "images", "skipped_updates")
"""The metric columns of `results.csv` (`images`: the number of test images; `skipped_updates`: the share
of the run's updates skipped for non-finite values, empty where its results.json does not record it)."""
EXTRA_COLUMNS = ("protocol", "method", "label", "cell", "excluded")
"""The descriptive columns of `results.csv`: the test protocol, the grid's method and label, the cell's folder
name, and why the tables leave the row out (`skipped updates`; empty for the rows they use)."""


def cell_folder(grid_out: Path, cell: Cell) -> RunFolder:
    """The `RunFolder` of `cell` in the grid folder `grid_out` (`cells/<cell name>`)."""
    return RunFolder(grid_out / "cells" / cell.name)


def cell_finished(out: Path, cell: Cell) -> bool:
    """A finished run folder, or an archived one: its `ARCHIVED_FILES` and no checkpoint left
    (an archive keeps no weights; an interrupted run always has a checkpoint.pt or no results)."""
    folder = cell_folder(out, cell)
    if folder.finished:
        return True
    return all((folder.path / name).is_file() for name in ARCHIVED_FILES) and not folder.checkpoint.exists() \
        and not folder.weights.exists()


def holds_cell(cell: Cell, out: Path) -> bool:
    """Whether the cell's folder was trained with the cell's config (not an edited grid's).

    The same test as ``RunFolder.holds``, its two configs cached: the driver asks it of every
    cell after every cell, and resolving a config takes OmegaConf a good part of a second."""
    saved = cell_folder(out, cell).config
    if not saved.is_file():
        return True
    return _saved_yaml(str(saved), saved.stat().st_mtime_ns) == _resolved_yaml(
        cell.method.recipe, json.dumps(dict(cell.overrides)))  # in order: the YAML keeps it


@functools.lru_cache(maxsize=4096)
def _saved_yaml(path: str, mtime_ns: int) -> str:
    return config_to_yaml(load_config(path))


@functools.lru_cache(maxsize=4096)
def _resolved_yaml(recipe: str, overrides: str) -> str:
    return config_to_yaml(create_recipe(recipe, overrides=json.loads(overrides)).config)


def _stamp(path: Path) -> tuple[int, int] | None:
    try:
        stat = path.stat()
    except OSError:
        return None
    return stat.st_mtime_ns, stat.st_size


def cell_problem(out: Path, cell: Cell) -> str | None:
    """Why a finished cell's files cannot be used, naming the file (None: they can): a results.json,
    metrics.jsonl or machine.jsonl that does not read back as the run wrote it, or a model.safetensors
    that cannot be read, whose tensors do not match its digest or that stores another config
    (`RunFolder.verify_weights`). The answer is cached per file state."""
    folder = cell_folder(out, cell)
    files = (folder.results, folder.metrics, folder.machine, folder.weights)
    return _problem(str(folder.path), tuple(_stamp(path) for path in files), cell.method.recipe,
                    json.dumps(dict(cell.overrides)))


@functools.lru_cache(maxsize=4096)
def _problem(path: str, stamps: tuple, recipe: str, overrides: str) -> str | None:
    folder = RunFolder(path)
    hint = "the cell is left out: repair or delete the file, or delete the cell's folder to train it again"
    try:
        folder.read_results()
        if folder.metrics.is_file():
            folder.read_metrics()
        folder.read_machines()
        if folder.weights.is_file():  # its digest, and the config stored with it (the cell's)
            folder.verify_weights(create_recipe(recipe, overrides=json.loads(overrides)).config)
    except (ConfigError, OSError) as error:
        return f"{str(error).splitlines()[0]}; {hint}"
    return None


def skipped_share(results: dict[str, Any]) -> float | None:
    """The share of a run's updates skipped for non-finite values, from its results.json (the largest
    under its test sets); None where it is not recorded (results written before it was)."""
    shares = [m.get(SKIPPED_FIELD) for m in results.values() if isinstance(m, dict)]
    numbers = [float(v) for v in shares if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    return max(numbers) if numbers else None


def skipped_flag(results: dict[str, Any]) -> str | None:
    """Why a finished cell is kept out of the tables (more than `MAX_SKIPPED_SHARE` of its updates were
    skipped: results a run refuses to write now, kept from before it did), or None."""
    share = skipped_share(results)
    if share is None or share <= MAX_SKIPPED_SHARE:
        return None
    return (f"{100 * share:.3g} % of its updates were skipped for non-finite values (on_nonfinite=skip), more than "
            f"{MAX_SKIPPED_SHARE:.0%}: kept out of the tables")


@dataclass
class GridState:
    """What a grid's folder holds, cell by cell, in the grid's order: `finished` (cell, results.json) the
    tables use; `flagged` (cell, results.json, reason), finished with skipped updates and kept out;
    `damaged` (cell, reason), finished but a file of it unreadable; `other_config`, finished with
    another config (an edited grid); `missing`, not finished (not run yet, failed or running);
    `skipped` (cell, share), the finished cells that skipped some updates, within `MAX_SKIPPED_SHARE`."""
    finished: list[tuple[Cell, dict[str, dict]]] = field(default_factory=list)
    flagged: list[tuple[Cell, dict[str, dict], str]] = field(default_factory=list)
    damaged: list[tuple[Cell, str]] = field(default_factory=list)
    other_config: list[Cell] = field(default_factory=list)
    missing: list[Cell] = field(default_factory=list)
    skipped: list[tuple[Cell, float]] = field(default_factory=list)


def grid_state(grid: Grid, out: Path) -> GridState:
    """Every cell of ``grid`` in the folder ``out``, sorted into a `GridState`."""
    state = GridState()
    for cell in grid.cells:
        if not cell_finished(out, cell):
            state.missing.append(cell)
        elif not holds_cell(cell, out):
            state.other_config.append(cell)
        elif (problem := cell_problem(out, cell)) is not None:
            state.damaged.append((cell, problem))
        else:
            results = cell_folder(out, cell).read_results()
            flag = skipped_flag(results)
            if flag is None:
                state.finished.append((cell, results))
                if (share := skipped_share(results)) is not None and share > 0:
                    state.skipped.append((cell, share))
            else:
                state.flagged.append((cell, results, flag))
    return state


def finished_results(grid: Grid, out: Path) -> list[tuple[Cell, dict[str, dict]]]:
    """(cell, results.json) of every finished cell trained with its config whose files read back and
    that skipped no update, in the grid's order: the cells the tables use."""
    return grid_state(grid, out).finished


def write_results_csv(grid: Grid, out: Path, state: GridState | None = None) -> Path:
    """A row per finished cell × test set: recipe, encoder, train, test, seed, the metrics, then
    protocol, method id, method label, cell folder and why the tables leave it out (flagged cells)."""
    state = state or grid_state(grid, out)
    flagged = {cell.name for cell, _, _ in state.flagged}
    cells = [(cell, results) for cell, results, _ in state.flagged] + state.finished
    order = {cell.name: index for index, cell in enumerate(grid.cells)}
    rows = []
    for cell, results in sorted(cells, key=lambda item: order[item[0].name]):
        for test in grid.test:
            metrics = results.get(test, {})
            rows.append([cell.method.recipe, cell.encoder, cell.train, test, cell.seed,
                         *(metrics.get(k, "") for k in METRIC_COLUMNS),
                         metrics.get("protocol", ""), cell.method.id, cell.method.label, cell.name,
                         "skipped updates" if cell.name in flagged else ""])

    def write(path: Path) -> None:
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow([*RESULT_COLUMNS, *METRIC_COLUMNS, *EXTRA_COLUMNS])
            writer.writerows(rows)

    return atomic_write(out / "results.csv", write)
