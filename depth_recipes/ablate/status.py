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


def read_status(out: Path) -> dict[str, dict[str, Any]]:
    path = out / "status.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def write_status(out: Path, outcomes: Iterable[CellOutcome]) -> None:
    """Merge ``outcomes`` into ``status.json`` (a record, not a state: the folders are the state);
    a skipped cell keeps the outcome recorded when it ran."""
    status = read_status(out)
    for outcome in outcomes:
        if outcome.status != "skipped" or outcome.cell not in status:
            status[outcome.cell] = dataclasses.asdict(outcome)
    atomic_write_text(out / "status.json", json.dumps(status, indent=1))


def write_grid_copy(grid: Grid, out: Path) -> None:
    atomic_write_text(out / "grid.yaml", yaml.safe_dump(dict(grid.source), sort_keys=False))
