"""The ablation folder's records: ``status.json`` (the last outcome of every cell a driver ran)
and ``grid.yaml`` (the grid as last run)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from ..files import atomic_write_text
from .backends import CellOutcome
from .schema import Grid

__all__ = ["read_status", "write_status", "write_grid_copy"]


# What write_status writes per cell: a CellOutcome as a mapping.
OUTCOME_FIELDS = {"cell": "str", "status": "str", "wall_s": "number", "log": "str", "message": "str", "host": "str"}
STATUSES = ("finished", "skipped", "flagged", "failed")


def read_status(out: Path) -> dict[str, dict[str, Any]]:
    """The cells' last recorded outcomes in `out/status.json`, by cell name (empty without the file),
    checked against what `write_status` writes: else DamagedFileError naming the file and the field
    (a record only: deleting it loses no cell)."""
    from ..training.run_folder import DamagedFileError, check_fields

    path = out / "status.json"
    if not path.is_file():
        return {}
    hint = "delete it (a record only: the cells' folders are the state) and run the grid again"

    def refuse(constant: str) -> None:
        raise DamagedFileError(f"{path} holds {constant}, which write_status never writes: {hint}")

    try:
        status = json.loads(path.read_text(), parse_constant=refuse)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DamagedFileError(f"{path} cannot be read ({error}): {hint}") from error
    if not isinstance(status, dict):
        raise DamagedFileError(f"{path} does not hold a mapping of cells to outcomes: {hint}")
    for cell, outcome in status.items():
        check_fields(outcome, f"{path}: {cell}", OUTCOME_FIELDS, required=tuple(OUTCOME_FIELDS))
        if outcome["status"] not in STATUSES:
            raise DamagedFileError(f"{path}: {cell}.status is {outcome['status']!r}, not one of {', '.join(STATUSES)}: "
                                   f"{hint}")
    return status


def write_status(out: Path, outcomes: Iterable[CellOutcome]) -> None:
    """Merge ``outcomes`` into ``status.json`` (a record, not a state: the folders are the state);
    a skipped cell keeps the outcome recorded when it finished, and replaces any other (a cell that
    failed, then was finished by another run, is no longer recorded as failed)."""
    status = read_status(out)
    for outcome in outcomes:
        if outcome.status != "skipped" or status.get(outcome.cell, {}).get("status") != "finished":
            status[outcome.cell] = dataclasses.asdict(outcome)
    atomic_write_text(out / "status.json", json.dumps(status, indent=1))


def write_grid_copy(grid: Grid, out: Path) -> None:
    """Write the grid as last run to `out/grid.yaml` (atomically)."""
    atomic_write_text(out / "grid.yaml", yaml.safe_dump(dict(grid.source), sort_keys=False))
