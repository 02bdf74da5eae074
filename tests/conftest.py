import hashlib
import json
import os
import shutil

import pytest
import torch

from .helpers import session_settings

session_settings()

torch.set_num_threads(1)


def pytest_collection_modifyitems(items):
    """The slow tests that no module fixture ties to its module's worker go first: pytest-xdist
    hands out the groups, then the single tests, in this order, and a long test handed out last
    is a tail that one worker runs while the other idles (longest first, the classic schedule)."""

    def first(item) -> bool:
        marks = getattr(item.module, "pytestmark", [])
        tied = any(m.name == "xdist_group" for m in (marks if isinstance(marks, list) else [marks]))
        own_group = any(m.name == "xdist_group" for m in item.own_markers)
        return bool(item.get_closest_marker("slow")) and (not tied or own_group)

    items.sort(key=lambda item: not first(item))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """``tiny_run(recipe, **overrides)``: the folder of that tiny run (tests/tiny.py), trained once
    per test session and shared, by pytest-xdist's workers too (the first to ask trains it under a
    file lock): a test may read it, never change it (``tiny_run_copy`` for that)."""
    from filelock import FileLock

    from depth_recipes.pipeline import run_recipe
    from depth_recipes.recipes import create_recipe

    from .tiny import TINY

    # xdist gives each worker its own basetemp under one session folder; alone, basetemp is that folder
    shared = tmp_path_factory.getbasetemp()
    shared = shared.parent if os.environ.get("PYTEST_XDIST_WORKER") else shared

    def get(recipe: str, **overrides):
        key = hashlib.sha256(json.dumps([recipe, overrides], sort_keys=True).encode()).hexdigest()[:12]
        folder = shared / "tiny_runs" / f"{recipe}-{key}"
        folder.parent.mkdir(exist_ok=True)
        with FileLock(str(folder) + ".lock"):
            if not (folder / "results.json").is_file():
                run_recipe(create_recipe(recipe, overrides={**TINY, **overrides}), folder, progress=False)
        return folder

    return get


@pytest.fixture
def tiny_run_copy(tiny_run, tmp_path):
    """``tiny_run_copy(recipe, **overrides)``: a private copy of the shared run's folder."""

    def get(recipe: str, **overrides):
        copy = tmp_path / f"{recipe}-copy"
        shutil.copytree(tiny_run(recipe, **overrides), copy)
        return copy

    return get
