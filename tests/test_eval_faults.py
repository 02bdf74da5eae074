"""`eval` and `export-pointcloud` under a hostile user: a weights file is scored as its run folder
is (the run's config stored with the weights), and the line on stderr says what was assumed."""

from __future__ import annotations

import pytest

from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import create_recipe
from depth_recipes.training import RunFolder
from depth_recipes.training.run_folder import assumed_config_note, stored_run_config

from .tiny import TINY

pytestmark = pytest.mark.xdist_group("eval_faults")  # its module fixture is built once

# The run trains and tests on the replica stand-in (intra-dataset), with options of its own.
SMALL = {**TINY, "data.train_limit": 8, "data.test_limit": 3, "data.test": ["synthetic/replica"]}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_faults") / "run"
    run_recipe(create_recipe("supervised", overrides=SMALL), out, progress=False)
    return RunFolder(out)


def test_the_stored_config_and_the_note_without_the_cli(finished, tmp_path):
    stored = stored_run_config(finished.weights)
    assert stored == finished.saved_config()
    (tmp_path / "garbage.safetensors").write_bytes(b"\x08")
    assert stored_run_config(tmp_path / "garbage.safetensors") is None  # load_weights names it
    note = assumed_config_note(finished.weights, stored, stored, "synthetic/va")
    assert "data.train=synthetic/replica: synthetic/va is scored zero-shot" in note
    assert "data.options.synthetic/va={'environments': 2, 'views_per_environment': 3}" in note
