"""NeRF folders under a hostile user: a subset of the depth sources run again, a depth run replaced
or damaged under a finished variant, a depth model none of whose predictions supervises a ray.

The depth models are untrained test_resnet networks written as finished run folders; the NeRFs
train for two steps on 12 × 12 views (the command's defaults otherwise, so `main` runs the same)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from depth_recipes.cli import main
from depth_recipes.nerf import NerfSettings, run_nerf
from depth_recipes.recipes import create_recipe
from depth_recipes.training import RunFolder, build_model

from .tiny import TINY

pytestmark = pytest.mark.xdist_group("nerf")

SETTINGS = NerfSettings(size=(12, 12), train_views=3, test_views=1, steps=2)
ARGS = ["--train-views", "3", "--test-views", "1", "--size", "12", "12", "--steps", "2", "--device", "cpu"]
"""The command line of `SETTINGS`."""


def quiet(*_):
    return None


def depth_run(path: Path, seed: int = 0, **overrides) -> Path:
    """A finished run folder of an untrained test_resnet (config.yaml, model.safetensors with its
    digest and config)."""
    recipe = create_recipe("supervised", overrides={**TINY, **overrides})
    folder = RunFolder(path)
    path.mkdir(parents=True, exist_ok=True)
    folder.write_config(recipe.config)
    torch.manual_seed(seed)
    folder.write_weights(build_model(recipe.config), recipe.config)
    return path


def test_a_subset_of_the_depth_sources_keeps_the_other_finished_variants(tmp_path):
    out = tmp_path / "nerf"
    first = run_nerf(out, SETTINGS, ["none", "gt"], progress=False, log=quiet)
    lines: list[str] = []
    again = run_nerf(out, SETTINGS, ["gt"], progress=False, log=lines.append)
    assert list(again) == ["gt", "none"] and again == {k: first[k] for k in ("gt", "none")}
    assert json.loads((out / "results.json").read_text()) == again
    assert "kept from earlier commands: none" in lines
    page = (out / "report.html").read_text()
    assert "<td>none</td>" in page and "<td>gt</td>" in page


def test_a_variant_of_a_run_folder_replaced_since_is_refused(tmp_path, capsys):
    run = depth_run(tmp_path / "dsl")
    out = tmp_path / "nerf"
    run_nerf(out, SETTINGS, [str(run)], progress=False, log=quiet)
    assert run_nerf(out, SETTINGS, [str(run)], progress=False, log=quiet)  # the same weights: reused
    depth_run(run, seed=1)  # another model trained into the folder
    argv = ["nerf", "--out", str(out), *ARGS, "--depth", str(run)]
    with pytest.raises(ValueError, match="was trained on the depth of other weights"):
        run_nerf(out, SETTINGS, [str(run)], progress=False, log=quiet)
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"delete {out / 'variants' / 'dsl'}" in err


def test_a_depth_model_that_supervises_no_ray_is_refused(tmp_path):
    run = depth_run(tmp_path / "far", **{"model.min_depth": 20.0, "model.max_depth": 30.0})  # beyond the room
    out = tmp_path / "nerf"
    with pytest.raises(ValueError, match="none of its model's 432 predicted depths .* supervises a ray"):
        run_nerf(out, SETTINGS, ["none", str(run)], progress=False, log=quiet)
    assert not (out / "variants").exists()  # refused before any variant trained


def _tamper(weights: Path) -> None:
    """Change one tensor of a run's model.safetensors, keeping the digest stored with the old ones."""
    with safe_open(str(weights), "pt") as f:
        metadata = f.metadata()
    tensors = load_file(str(weights))
    name = next(k for k, v in tensors.items() if v.is_floating_point())
    tensors[name] = tensors[name] + 1
    save_file(tensors, str(weights), metadata)


@pytest.mark.parametrize("command", ["nerf", "eval", "export-pointcloud"])
def test_weights_that_fail_their_digest_are_refused(tmp_path, capsys, command):
    run = depth_run(tmp_path / "dsl")
    _tamper(run / "model.safetensors")
    argv = {"nerf": ["nerf", "--out", str(tmp_path / "nerf"), *ARGS, "--depth", str(run)],
            "eval": ["eval", str(run), "--data", "synthetic/va"],
            "export-pointcloud": ["export-pointcloud", str(run), "--data", "synthetic/va", "--out",
                                  str(tmp_path / "x.ply")]}[command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{run / 'model.safetensors'} is damaged" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.ply").exists() and not (tmp_path / "nerf" / "variants").exists()
