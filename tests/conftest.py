import json
import os
import shutil

import pytest
import torch
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", deadline=None, max_examples=25, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", deadline=None, max_examples=200)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """``tiny_run(recipe, **overrides)``: the folder of that tiny run (tests/tiny.py), trained once
    per session and shared: a test may read it, never change it (``tiny_run_copy`` for that)."""
    from depth_recipes.pipeline import run_recipe
    from depth_recipes.recipes import create_recipe

    from .tiny import TINY

    folders = {}

    def get(recipe: str, **overrides):
        key = (recipe, json.dumps(overrides, sort_keys=True))
        if key not in folders:
            folder = tmp_path_factory.mktemp(recipe) / "run"
            run_recipe(create_recipe(recipe, overrides={**TINY, **overrides}), folder, progress=False)
            folders[key] = folder
        return folders[key]

    return get


@pytest.fixture
def tiny_run_copy(tiny_run, tmp_path):
    """``tiny_run_copy(recipe, **overrides)``: a private copy of the shared run's folder."""

    def get(recipe: str, **overrides):
        copy = tmp_path / f"{recipe}-copy"
        shutil.copytree(tiny_run(recipe, **overrides), copy)
        return copy

    return get
