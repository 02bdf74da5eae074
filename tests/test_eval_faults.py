"""`eval` and `export-pointcloud` under a hostile user: a weights file is scored as its run folder
is (the run's config stored with the weights), and the line on stderr says what was assumed."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from depth_recipes.cli import main
from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import create_recipe
from depth_recipes.training import RunFolder, build_model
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


def evaluated(capsys, *args: str) -> tuple[dict, list[str]]:
    """`depth-recipes eval ARGS --json`: the metrics and the stderr lines."""
    assert main(["eval", *args, "--json"]) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out), captured.err.strip().splitlines()


def test_a_weights_file_is_scored_as_its_run_folder(finished, capsys):
    """The stored config's data.train (the protocol) and data.options (the images) are used, not
    the defaults: the file's score is the folder's."""
    from_folder, _ = evaluated(capsys, str(finished.path), "--data", "synthetic/replica")
    from_file, err = evaluated(capsys, str(finished.weights), "--data", "synthetic/replica")
    assert from_file == from_folder
    stored = finished.read_results()["synthetic/replica"]
    assert {k: stored[k] for k in from_file["synthetic/replica"]} == from_file["synthetic/replica"]
    assert from_file["synthetic/replica"]["protocol"] == "intra" and from_file["synthetic/replica"]["images"] == 3
    assert len(err) == 1 and err[0].startswith(f"note: {finished.weights}: the config of its supervised run is reused")
    assert "data.train=synthetic/replica: synthetic/replica is scored intra-dataset" in err[0]
    assert "data.test_limit=3" in err[0]


def test_a_checkpoint_file_is_scored_with_its_stored_config(finished, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(finished.path, out)
    from_file, err = evaluated(capsys, str(out / "checkpoint.pt"), "--data", "synthetic/replica")
    assert from_file["synthetic/replica"]["protocol"] == "intra" and "the config of its supervised run" in err[0]


def test_a_plain_state_dict_says_the_defaults_are_assumed(finished, tmp_path, capsys):
    from depth_recipes.training import build_model, load_weights

    model = load_weights(build_model(finished.saved_config()), finished.weights)
    plain = tmp_path / "plain.pt"
    torch.save(model.state_dict(), plain)
    args = [f"{k}={json.dumps(v)}" for k, v in {"model.encoder": "test_resnet", "data.size": [32, 32]}.items()]
    results, err = evaluated(capsys, str(plain), "--data", "synthetic/replica", *args)
    assert results["synthetic/replica"]["protocol"] == "cross"  # the default data.train is another dataset
    assert len(err) == 1 and f"{plain} stores no run config: the defaults are assumed" in err[0]
    assert "is scored zero-shot" in err[0]


def test_the_stored_config_and_the_note_without_the_cli(finished, tmp_path):
    stored = stored_run_config(finished.weights)
    assert stored == finished.saved_config()
    (tmp_path / "garbage.safetensors").write_bytes(b"\x08")
    assert stored_run_config(tmp_path / "garbage.safetensors") is None  # load_weights names it
    note = assumed_config_note(finished.weights, stored, stored, "synthetic/va")
    assert "data.train=synthetic/replica: synthetic/va is scored zero-shot" in note
    assert "data.options.synthetic/va={'environments': 2, 'views_per_environment': 3}" in note


@pytest.mark.parametrize("command", ["eval", "export-pointcloud"])
def test_a_dpt_model_at_a_size_its_patch_does_not_divide_is_one_line(tmp_path, capsys, command):
    """A ViT's weights scored at data.size=[40, 40] with patch 16: refused naming the sizes on
    either side, not a traceback from the forward pass."""
    config = create_recipe("supervised", overrides={**TINY, "model.encoder": "test_vit", "model.decoder": "dpt"}).config
    folder = RunFolder(tmp_path / "run")
    folder.path.mkdir()
    folder.write_weights(build_model(config), config)
    folder.write_config(config)
    args = [f"data.size={json.dumps([40, 40])}"] + (["--out", str(tmp_path / "p.ply")] if command != "eval" else [])
    assert main([command, str(folder.path), "--data", "synthetic/va", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("model.encoder=test_vit (model.decoder=dpt) cannot take data.size=[40, "
                                             "40]: its patch 16×16 must divide each side (data.size=[32, 32] or "
                                             "[48, 48])"), err


NEGATIVE_MODEL = '''
import torch
from torch import nn


class Negative(nn.Module):
    """Depth as minus a softplus: never positive, whatever it learns."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 1, 3, padding=1)

    def forward(self, x):
        return -nn.functional.softplus(self.conv(x))


def build():
    return Negative()
'''


def test_an_own_model_predicting_depth_not_above_zero_is_refused_before_training(tmp_path, capsys):
    (tmp_path / "negative.py").write_text(NEGATIVE_MODEL)
    overrides = {**TINY, "model.factory": f"{tmp_path / 'negative.py'}:build"}
    args = [f"{k}={json.dumps(v)}" for k, v in overrides.items()]
    assert main(["run", "supervised", "--out", str(tmp_path / "run"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "predicts depth ≤ 0 for a black image" in err[0], err
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


class Zero(torch.nn.Module):
    """Depth 0 everywhere (a weight that trained to zero): clamped, it would score as a constant."""

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.zeros(()))

    def forward(self, x):
        return x[:, :1] * self.scale


@pytest.mark.parametrize("test", ["synthetic/replica", "synthetic/va"])  # intra-dataset, then zero-shot
def test_depth_not_above_zero_is_not_scored_under_either_protocol(test):
    from depth_recipes.protocols import NonPositivePredictionError, evaluate_all

    config = create_recipe("supervised", overrides={**TINY, "data.test": [test], "data.test_limit": 2}).config
    with pytest.raises(NonPositivePredictionError, match=r"eval .*: the model predicts depth ≤ 0 \(2048 of 2048 "
                                                         r"pixels in images 0-1\); depth is positive metres"):
        evaluate_all(Zero(), config, progress=False)
