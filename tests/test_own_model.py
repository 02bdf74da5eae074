"""Your own model (``model.factory``): examples/own_model.py's UNet through the recipes, the
CLI's eval and export-pointcloud, a SIGKILL and resume, the NeRF depth source, the errors."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from depth_recipes.cli import main
from depth_recipes.models import build_factory_model, load_factory
from depth_recipes.recipes import ConfigError, create_recipe
from depth_recipes.training import RunFolder, build_model, load_weights

from .tiny import TINY

ROOT = Path(__file__).resolve().parents[1]
FACTORY = {"model.factory": "examples.own_model:build", "model.factory_args": {"width": 4, "levels": 2}}
RECIPES = ["supervised", "meta_only", "meta_init", "pretrain", "grad_accum", "maml"]


def cli_args(overrides: dict) -> list[str]:
    return [f"{key}={json.dumps(value)}" for key, value in overrides.items()]  # JSON is YAML


def same_weights(a: Path, b: Path) -> bool:
    first, second = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


def error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_the_factory_builds_the_example_and_the_init_depth_hook_applies():
    config = create_recipe("meta_init", overrides={**TINY, **FACTORY}).config
    model = build_model(config, init_depth=2.5)
    assert type(model).__name__ == "UNet" and model.min_depth == 0.1
    model.eval()
    with torch.no_grad():
        depth = model(torch.rand(2, 3, 32, 48))
    assert depth.shape == (2, 1, 32, 48) and bool(((depth > 0.1) & (depth < 10)).all())
    from depth_recipes.models import disp_to_depth

    assert float(disp_to_depth(torch.sigmoid(model.head.bias.detach()), 0.1, 10.0)) == pytest.approx(2.5, rel=1e-5)


@pytest.mark.parametrize("name", [n if n == "meta_init" else pytest.param(n, marks=pytest.mark.slow) for n in RECIPES])
def test_every_recipe_trains_and_evaluates_an_own_model(tiny_run, name):
    folder = RunFolder(tiny_run(name, **FACTORY))
    assert folder.finished
    results = folder.read_results()
    assert set(results) == {"synthetic/va"} and 0 < results["synthetic/va"]["abs_rel"] < 10
    weights = load_file(folder.weights)
    assert "head.weight" in weights and not any(k.startswith("encoder.") for k in weights)  # the UNet's own


def test_eval_and_export_pointcloud_build_the_factory_model(tiny_run, tmp_path, capsys):
    run = tiny_run("meta_init", **FACTORY)
    assert main(["eval", str(run), "--data", "synthetic/va", "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)
    assert scored["synthetic/va"]["abs_rel"] == pytest.approx(RunFolder(run).read_results()["synthetic/va"]["abs_rel"])
    # A bare weights file: its metadata's config names the factory (no overrides needed for the model).
    assert main(["eval", str(run / "model.safetensors"), "--data", "synthetic/va", "--json",
                 *cli_args({"data.size": TINY["data.size"], "data.options": TINY["data.options"],
                            "data.train": TINY["data.train"]})]) == 0
    assert json.loads(capsys.readouterr().out)["synthetic/va"]["abs_rel"] == pytest.approx(
        scored["synthetic/va"]["abs_rel"])
    ply = tmp_path / "own.ply"
    assert main(["export-pointcloud", str(run), "--data", "synthetic/va", "--out", str(ply)]) == 0
    assert ply.stat().st_size > 0


def test_the_nerf_depth_source_uses_the_models_own_range(tiny_run):
    from depth_recipes.nerf.supervision import predict_depth

    depth, low, high = predict_depth(tiny_run("meta_init", **FACTORY), torch.rand(2, 3, 24, 24), torch.device("cpu"))
    assert depth.shape == (2, 24, 24) and (low, high) == (0.1, 10.0)  # the UNet's attributes


KILL_SCRIPT = """
import os, signal, sys
from depth_recipes.cli import main
from depth_recipes.training import RunFolder

save = RunFolder.save_checkpoint


def save_then_die(self, state):  # SIGKILL right after the first checkpoint inside the meta stage
    save(self, state)
    if state["progress"]["stage"] == 0 and state["progress"]["update"] > 0:
        os.kill(os.getpid(), signal.SIGKILL)


if sys.argv[1] == "kill":
    RunFolder.save_checkpoint = save_then_die
sys.exit(main(sys.argv[2:]))
"""


def kill_and_rerun(tmp_path: Path, args: list[str]) -> tuple[Path, Path]:
    """``depth-recipes run meta_init ARGS`` into a reference folder (in this process), and (as a
    script, from the repository) into a second one killed inside the meta stage and then run
    again: both folders."""
    script = tmp_path / "run.py"
    script.write_text(KILL_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def run(mode: str, out: Path) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(script), mode, "run", "meta_init", "--out", str(out), *args],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)

    reference, killed = tmp_path / "reference", tmp_path / "killed"
    with contextlib.chdir(ROOT):
        assert main(["run", "meta_init", "--out", str(reference), *args]) == 0
    done = run("kill", killed)
    assert done.returncode == -signal.SIGKILL, done.stderr[-3000:]
    assert not RunFolder(killed).finished
    assert run("plain", killed).returncode == 0
    return reference, killed


@pytest.mark.slow
def test_a_factory_run_through_the_cli_resumes_bit_identical_after_sigkill(tmp_path):
    """The CLI as a script (its sys.path lacks the repository: `examples` is found from the working
    directory), killed inside the meta stage, then the same command again."""
    reference, killed = kill_and_rerun(tmp_path, cli_args({**TINY, **FACTORY, "checkpoint_every": 2}))
    assert same_weights(reference, killed)
    assert RunFolder(killed).read_metrics() == RunFolder(reference).read_metrics()
    assert RunFolder(killed).read_results() == RunFolder(reference).read_results()


def test_the_factory_loader_takes_a_file_path_and_the_working_directory(tmp_path, monkeypatch):
    own = tmp_path / "factories_for_test" / "nets.py"
    own.parent.mkdir()
    own.write_text("import torch\n\ndef build(scale=1.0):\n    return torch.nn.Conv2d(3, 1, 1)\n")
    assert isinstance(build_factory_model(f"{own}:build"), torch.nn.Conv2d)
    assert load_factory(f"{own}:build") is load_factory(f"{own}:build")  # loaded once per process
    # A dotted module found from the working directory only (as the console script runs).
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    assert isinstance(build_factory_model("factories_for_test.nets:build", {"scale": 2.0}), torch.nn.Conv2d)


BAD_OWN = """
import torch

def number():
    return 3

class Half(torch.nn.Module):
    def forward(self, image):
        return image[:, :1, ::2, ::2] + 1

def half():
    return Half()
"""


@pytest.mark.parametrize("overrides, message", [
    ({"model.factory": "examples.own_model"}, "Invalid model.factory: 'examples.own_model' (expected"),
    ({"model.factory": "no_such_package_xyz.nets:build"}, "Invalid model.factory=no_such_package_xyz.nets:build: "
                                                         "cannot import no_such_package_xyz.nets"),
    ({"model.factory": "examples.own_model:missing"}, "examples.own_model has no 'missing'"),
    ({"model.factory": "examples.own_model:__all__"}, "is a list, not a callable"),
    ({"model.factory": "BAD:number"}, "returned a int, not a torch.nn.Module"),
    ({"model.factory": "BAD:half"}, "maps a 1×3×H×W image to (1, 1, 16, 16), not depth shaped (1, 1, 32, 32)"),
    ({"model.factory": "missing_dir/nets.py:build"}, "no such file"),
    ({**FACTORY, "model.factory_args": {"depth": 3}}, "(**model.factory_args) raised TypeError"),
    ({"model.factory_args": {"width": 4}}, "Invalid model.factory_args: they are model.factory's arguments"),
    ({**FACTORY, "model.pretrained_path": "weights.pt"}, "Invalid model.pretrained_path with model.factory"),
    ({**FACTORY, "model.layer_scale_init": 1.0}, "Invalid model.layer_scale_init with model.factory"),
    ({**FACTORY, "model.decoder": "dpt"}, "Invalid model.decoder with model.factory"),
    ({"model.factory": "BAD:half", "model.init_depth": 2.0}, "Invalid model.init_depth with model.factory=BAD:half: "
                                                              "its model has no set_init_depth(depth) hook"),
])
def test_a_bad_factory_is_one_line_naming_the_key(tmp_path, capsys, overrides, message):
    bad = tmp_path / "bad_own.py"
    bad.write_text(BAD_OWN)
    overrides = {k: v.replace("BAD", str(bad)) if isinstance(v, str) else v for k, v in overrides.items()}
    message = message.replace("BAD", str(bad))
    out = tmp_path / "run"
    assert main(["run", "supervised", "--out", str(out), *cli_args({**TINY, **overrides})]) == 2
    line = error_line(capsys)
    assert message in line and "model." in line, line
    assert not out.exists()  # refused before anything is written


def test_a_config_refuses_dpt_only_keys_without_dpt():
    with pytest.raises(ConfigError, match="model.encoder_args: they apply to model.decoder=dpt"):
        create_recipe("supervised", overrides={**TINY, "model.encoder_args": {"depth": 2}})


def test_an_own_models_weights_load_back(tiny_run):
    run = tiny_run("meta_init", **FACTORY)
    config = create_recipe("meta_init", overrides={**TINY, **FACTORY}).config
    model = load_weights(build_model(config), run / "model.safetensors")
    saved = load_file(run / "model.safetensors")
    assert all(torch.equal(model.state_dict()[k], v) for k, v in saved.items())


@pytest.mark.slow
def test_an_ablation_grid_of_an_own_model_runs_and_draws_its_depth_panels(tmp_path, monkeypatch):
    """Cells are subprocesses (python -m ...): the factory is found from the working directory."""
    from depth_recipes.ablate import parse_grid, run_grid

    monkeypatch.chdir(ROOT)
    shared = {k: v for k, v in TINY.items() if k not in ("model.encoder", "data.train", "data.test")}
    grid = parse_grid({"methods": ["supervised", "meta_init"], "encoders": ["test_resnet"],
                       "train": [TINY["data.train"]], "test": TINY["data.test"], "seeds": [0], "panels": 2,
                       "overrides": {**shared, **FACTORY}})
    out = tmp_path / "grid"
    assert run_grid(grid, out, threads=1).exit_status == 0
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 3 and all("synthetic/va" in row for row in rows[1:])
    assert "Depth on synthetic/va" in (out / "report.html").read_text()
