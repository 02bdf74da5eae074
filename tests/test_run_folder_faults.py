"""Run folders under a hostile user: who owns a folder, finished runs never retrained over their
weights, skipped updates recorded, metrics.jsonl's rows checked for continuity on resume."""

from __future__ import annotations

import contextlib
import fcntl
import json
import shutil

import pytest

from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import create_recipe
from depth_recipes.training import RunFolder
from depth_recipes.training.run_folder import LOCK_NAME, RunFolderError

from .tiny import TINY

pytestmark = pytest.mark.xdist_group("run_folder_faults")  # its module fixture is built once

SMALL = {**TINY, "data.train_limit": 8, "data.test_limit": 2}


def run(out, name="supervised", **overrides):
    return run_recipe(create_recipe(name, overrides={**SMALL, **overrides}), out, progress=False)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny supervised run without its checkpoint (keep_checkpoint=false)."""
    out = tmp_path_factory.mktemp("run_folder_faults") / "run"
    run(out, keep_checkpoint=False)
    return RunFolder(out)


def test_a_refused_run_removes_nothing_of_the_run_that_holds_the_lock(tmp_path, monkeypatch):
    """Two runs start on one fresh folder a moment apart: the one that finds the folder gone
    before its lock, then loses the lock, leaves the winner's folder and files alone."""
    out = tmp_path / "run"
    original = RunFolder.lock
    held: list = []

    @contextlib.contextmanager
    def winner_first(self):  # the other run creates the folder and takes its lock first
        self.path.mkdir(parents=True)
        handle = open(self.path / LOCK_NAME, "a+")
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.append(handle)
        (self.path / "checkpoint.pt").write_bytes(b"the winner's")
        with original(self):
            yield

    monkeypatch.setattr(RunFolder, "lock", winner_first)
    with pytest.raises(RunFolderError, match="is in use by another run"):
        run(out)
    assert (out / "checkpoint.pt").read_bytes() == b"the winner's"
    held[0].close()


def test_a_failed_start_in_a_folder_it_created_leaves_no_folder(tmp_path):
    with pytest.raises(Exception, match="make no full update"):
        run(tmp_path / "run", **{"train.batch_size": 64})
    assert not (tmp_path / "run").exists()
