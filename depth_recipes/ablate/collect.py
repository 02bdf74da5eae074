"""Collection: the finished cells of a grid, read from their run folders, and ``results.csv``."""

from __future__ import annotations

import csv
import functools
import json
from pathlib import Path

from ..files import atomic_write
from ..recipes import create_recipe
from ..recipes.config import config_to_yaml, load_config
from ..training.run_folder import RunFolder
from .schema import Cell, Grid

__all__ = ["RESULT_COLUMNS", "METRIC_COLUMNS", "EXTRA_COLUMNS", "cell_folder", "cell_finished", "holds_cell",
           "finished_results", "write_results_csv", "ARCHIVED_FILES", "ARCHIVED_IF_PRESENT"]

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
                  "images")
"""The metric columns of `results.csv` (`images`: the number of test images)."""
EXTRA_COLUMNS = ("protocol", "method", "label", "cell")
"""The descriptive columns of `results.csv`: the test protocol, the grid's method and label, the cell's folder name."""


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


def finished_results(grid: Grid, out: Path) -> list[tuple[Cell, dict[str, dict]]]:
    """(cell, results.json) of every finished cell trained with its config, in the grid's order."""
    found = []
    for cell in grid.cells:
        if cell_finished(out, cell) and holds_cell(cell, out):
            found.append((cell, cell_folder(out, cell).read_results()))
    return found


def write_results_csv(grid: Grid, out: Path) -> Path:
    """A row per finished cell × test set: recipe, encoder, train, test, seed, the metrics, then
    protocol, method id, method label and cell folder."""
    rows = []
    for cell, results in finished_results(grid, out):
        for test in grid.test:
            metrics = results.get(test, {})
            rows.append([cell.method.recipe, cell.encoder, cell.train, test, cell.seed,
                         *(metrics.get(k, "") for k in METRIC_COLUMNS),
                         metrics.get("protocol", ""), cell.method.id, cell.method.label, cell.name])

    def write(path: Path) -> None:
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow([*RESULT_COLUMNS, *METRIC_COLUMNS, *EXTRA_COLUMNS])
            writer.writerows(rows)

    return atomic_write(out / "results.csv", write)
