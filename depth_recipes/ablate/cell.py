"""The cell process: ``python -m depth_recipes.ablate.cell SPEC_JSON`` trains one cell's folder.

It dies with the process that started it (Linux's parent-death signal) and holds an exclusive
lock on its folder while it trains, so a killed driver leaves no stray writer behind and a
rerun never trains a folder twice at once.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from ..pipeline import run_recipe
from ..recipes import create_recipe
from .backends import PARENT_PID_VARIABLE

__all__ = ["main"]


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the one that started it dies (no orphaned cells).

    The signal follows the thread that started the process; the driver's pool threads live
    until their cells end, so it is the driver's death that fires it."""
    parent = os.environ.get(PARENT_PID_VARIABLE)
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if parent is not None and os.getppid() != int(parent):  # it died before the signal was armed
        os._exit(137)


def main(argv: Sequence[str]) -> int:
    """Train one cell: `argv[0]` is its spec (`cell_spec`, as JSON). It holds the folder's lock while
    it runs the recipe into the folder (`run_recipe`); on Linux it is killed when the driver that
    started it dies.

    Returns:
        0 (a failure raises, and the process exits non-zero).
    """
    _die_with_parent()
    spec = json.loads(argv[0])
    torch.set_num_threads(spec["threads"])
    folder = Path(spec["folder"])
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # waits out a writer left from an earlier driver
        recipe = create_recipe(spec["recipe"], overrides=spec["overrides"])
        print(f"cell {folder.name}: {recipe!r}", flush=True)
        start = time.monotonic()
        results = run_recipe(recipe, folder, progress=False)
        print(f"finished in {time.monotonic() - start:.1f} s: "
              + json.dumps({k: round(v["abs_rel"], 4) for k, v in results.items()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
