"""The CLI under bad input and unlucky machines, table-driven: each case is one command line (and
the folder it finds) that must exit with status 2 and one line naming what to fix, never a
traceback; a refused start leaves no folder behind."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

import depth_recipes.cli
import depth_recipes.training.run_folder
from depth_recipes.cli import main
from depth_recipes.recipes import ConfigError, create_recipe

T = ["model.encoder=test_resnet", "data.train=synthetic/replica", "data.test=[synthetic/va]", "data.size=[32,32]",
     "device=cpu", "data.options={synthetic/replica: {environments: 3, views_per_environment: 4}, "
     "synthetic/va: {environments: 2, views_per_environment: 2}}",
     "meta.epochs=1", "meta.batch_size=4", "meta.inner_steps=2", "train.epochs=1", "train.batch_size=4"]

GRID = """\
methods: [supervised]
encoders: [test_resnet]
train: [synthetic/replica]
test: [synthetic/va]
seeds: [0]
overrides: {data.size: [32, 32], device: cpu, train.epochs: 1}
"""


def _run_folder(name: str = "run"):
    """A finished run folder of an untrained test_resnet (config.yaml, model.safetensors)."""
    def setup(tmp: Path) -> None:
        import torch

        from depth_recipes.training import RunFolder, build_model

        recipe = create_recipe("supervised", overrides={"model.encoder": "test_resnet", "data.size": [32, 32],
                                                        "data.test": ["synthetic/va"], "device": "cpu"})
        (tmp / name).mkdir(parents=True)
        folder = RunFolder(tmp / name)
        folder.write_config(recipe.config)
        torch.manual_seed(0)
        folder.write_weights(build_model(recipe.config), recipe.config)
    return setup


def _dpt_run(name: str = "dpt"):
    """A finished run folder of an untrained two-block ViT-Tiny DPT trained at 32 × 32."""
    def setup(tmp: Path) -> None:
        from depth_recipes.training import RunFolder, build_model

        recipe = create_recipe("supervised", overrides={
            "model.decoder": "dpt", "model.encoder": "vit_tiny_patch16_224", "model.encoder_args": {"depth": 2},
            "model.pretrained": False, "data.size": [32, 32], "data.test": ["synthetic/va"], "device": "cpu"})
        (tmp / name).mkdir(parents=True)
        folder = RunFolder(tmp / name)
        folder.write_config(recipe.config)
        folder.write_weights(build_model(recipe.config), recipe.config)
    return setup


def _file(name: str, text: str | bytes):
    def setup(tmp: Path) -> None:
        path = tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return setup


def _grid(extra: str = "", base: str = GRID):
    return _file("grid.yaml", base + extra)


def _checkpoint(data: bytes):
    return _file("run/checkpoint.pt", data)


# (id, argv with {tmp}, setup(tmp) or None, a fragment of the one error line)
CASES = [
    # values that mean something else
    ("min_lr above lr", ["show", "supervised", "train.schedule=cosine", "train.lr=0.01", "train.min_lr=0.1"], None,
     "Invalid train.min_lr: 0.1 is above train.lr 0.01"),
    ("misspelled data.options key", ["show", "supervised", "data.options={synthetic/replika: {environments: 3}}"],
     None, "Unknown dataset 'synthetic/replika' in data.options (did you mean 'synthetic/replica'?)"),
    ("empty --out", ["run", "supervised", "--out", "", *T], None, "Invalid run folder: ''"),
    ("empty ablate --out", ["ablate", "{tmp}/grid.yaml", "--out", ""], _grid(), "Invalid run folder: ''"),
    ("seed beyond 64 bits", ["show", "supervised", "seed=99999999999999999999"], None, "Invalid seed"),
    ("unknown on_nonfinite", ["show", "supervised", "on_nonfinite=ignore"], None,
     "Invalid on_nonfinite: 'ignore' (valid: raise, skip)"),
    # override syntax
    ("YAML error in a value", ["show", "supervised", "data.size=[32,"], None,
     "Invalid override 'data.size=[32,'"),
    ("a value the shell split", ["show", "supervised", "data.size=[32,", "32]"], None,
     "quote the whole key=value"),
    ("nested unknown key", ["show", "supervised", "model.foo.bar=1"], None, "Unknown config key 'model.foo.bar'"),
    # the run folder
    ("--out is a file", ["run", "supervised", "--out", "{tmp}/file", *T], _file("file", "x"),
     "File exists: {tmp}/file"),
    ("--out under a file", ["run", "supervised", "--out", "{tmp}/file/run", *T], _file("file", "x"),
     "Not a directory: {tmp}/file/run"),
    ("empty checkpoint.pt", ["run", "supervised", "--out", "{tmp}/run", *T], _checkpoint(b""),
     "{tmp}/run/checkpoint.pt cannot be read"),
    ("garbage checkpoint.pt", ["run", "supervised", "--out", "{tmp}/run", *T], _checkpoint(os.urandom(4096)),
     "{tmp}/run/checkpoint.pt cannot be read"),
    ("truncated checkpoint.pt", ["run", "supervised", "--out", "{tmp}/run", *T],
     _checkpoint(b"PK\x03\x04" + b"\0" * 64), "{tmp}/run/checkpoint.pt cannot be read"),
    ("empty config.yaml beside a checkpoint", ["run", "supervised", "--out", "{tmp}/run", *T],
     lambda tmp: (_file("run/config.yaml", "")(tmp), _checkpoint(b"x")(tmp)), "{tmp}/run/config.yaml"),
    ("eval of an empty config.yaml", ["eval", "{tmp}/run", "--data", "synthetic/va"],
     _file("run/config.yaml", ""), "{tmp}/run/config.yaml names no recipe"),
    ("damaged weights of a finished folder", ["run", "supervised", "--out", "{tmp}/run", *T],
     lambda tmp: (_file("run/results.json", "")(tmp), _file("run/model.safetensors", b"\x08")(tmp)),
     "{tmp}/run/model.safetensors cannot be read"),
    ("eval of a folder without config", ["eval", "{tmp}", "--data", "synthetic/va"], None, "is not a run folder"),
    ("demo --out ''", ["demo", "--out", ""], None, "Invalid --out '': name the demo's folder"),
    ("export-pointcloud --out ''", ["export-pointcloud", "{tmp}/run", "--data", "synthetic/va", "--out", ""],
     _run_folder(), "Invalid --out '': name the .ply file to write"),
    ("DPT run at another size", ["eval", "{tmp}/dpt", "--data", "synthetic/va", "data.size=[48,48]"], _dpt_run(),
     "trained at data.size=[32, 32]: its position embedding is built for that size, so it is evaluated at "
     "data.size=[32, 32] only (drop data.size=[48, 48])"),
    ("DPT weights file at another size", ["export-pointcloud", "{tmp}/dpt/model.safetensors", "--data",
                                          "synthetic/va", "--out", "{tmp}/x.ply", "data.size=[48,48]"], _dpt_run(),
     "{tmp}/dpt/model.safetensors is a DPT model (model.encoder=vit_tiny_patch16_224) trained at data.size=[32, 32]"),
    ("loader option the loader does not take", ["run", "supervised", "--out", "{tmp}/run", *T,
                                                "data.options={synthetic/replica: {colour: red}}"], None,
     "synthetic/replica's loader takes no 'colour'"),
    ("batch larger than the data", ["run", "meta_only", "--out", "{tmp}/run", *T, "data.train_limit=3"], None,
     "lower meta.batch_size or raise data.train_limit"),
    ("unknown encoder", ["run", "supervised", "--out", "{tmp}/run", *T, "model.encoder=resnet_fifty"], None,
     "Unknown encoder 'resnet_fifty'"),
    ("encoder that cannot take the size", ["run", "supervised", "--out", "{tmp}/run", *T,
                                           "model.encoder=vit_tiny_patch16_224"], None,
     "model.encoder=vit_tiny_patch16_224 cannot take data.size=[32, 32]"),
    # grids
    ("grid id escaping --out", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"],
     _grid(base=GRID.replace("[supervised]", "[{name: supervised, id: ../../escape}]")), "invalid id '../../escape'"),
    ("grid boolean as a string", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"],
     _grid('error_variance: "no"\n'), "error_variance must be true or false, got 'no'"),
    ("grid panels not a count", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"], _grid("panels: abc\n"),
     "panels must be a count"),
    ("grid duplicate key", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"], _grid("seeds: [1]\n"),
     "duplicate key 'seeds'"),
    ("grid cell overriding an axis", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"],
     _grid("cells: [{method: supervised, overrides: {seed: 3}}]\n"), "overrides sets seed"),
    ("grid scalar variant", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"],
     _grid(base=GRID.replace("[supervised]", "[{name: supervised, variants: {a: 3}}]")),
     "variants.a must be a mapping"),
    ("grid unknown encoder", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"],
     _grid(base=GRID.replace("[test_resnet]", "[resnet_fifty]")), "unknown encoder 'resnet_fifty'"),
    ("grid test-only training set", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out"],
     _grid(base=GRID.replace("train: [synthetic/replica]", "train: [synthetic/va]")),
     "synthetic/va is a test-only dataset"),
    ("collect of an empty folder", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out", "--collect"], _grid(),
     "holds no cells/ folder"),
    ("unreachable Ray cluster", ["ablate", "{tmp}/grid.yaml", "--out", "{tmp}/out", "--backend", "ray",
                                 "--ray-address", "127.0.0.1:1"], _grid(), "Could not reach the Ray cluster"),
]


@pytest.mark.parametrize("argv, setup, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_exits_2_with_one_line_naming_the_fix(tmp_path, capsys, argv, setup, message):
    if setup is not None:
        setup(tmp_path)
    before = _tree(tmp_path)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"depth-recipes {argv[0]}: error: "), err
    assert message.replace("{tmp}", str(tmp_path)) in err[0]
    if argv[0] == "run":  # a refused run claims nothing: no folder, no config.yaml, no tensorboard/
        assert _tree(tmp_path) == before


def _tree(folder: Path) -> list[Path]:
    """The files and folders under ``folder`` (a lock file in a folder that was there aside)."""
    return sorted(p.relative_to(folder) for p in folder.rglob("*") if p.name != ".run.lock")


def test_a_finished_folder_with_a_damaged_file_is_not_called_finished(tmp_path, capsys):
    from depth_recipes.training import RunFolder, build_model

    recipe = create_recipe("supervised", overrides=T)
    folder = RunFolder(tmp_path / "run")
    folder.path.mkdir()
    folder.write_config(recipe.config)
    folder.write_weights(build_model(recipe.config), recipe.config)
    folder.results.write_text("{}")
    folder.weights.write_bytes(folder.weights.read_bytes()[:100])  # truncated
    assert main(["run", "supervised", "--out", str(folder.path), *T]) == 2
    out, err = capsys.readouterr()
    assert "is finished" not in out and str(folder.weights) in err and len(err.strip().splitlines()) == 1


def test_full_disk_names_the_reason_and_the_file(tmp_path, capsys, monkeypatch):
    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(depth_recipes.training.run_folder, "atomic_write_text", full)
    assert main(["run", "supervised", "--out", str(tmp_path / "run"), *T]) == 2
    line = capsys.readouterr().err.strip()
    assert line == f"depth-recipes run: error: No space left on device: {tmp_path / 'run' / 'config.yaml'}"


def test_ctrl_c_on_run_prints_the_resume_hint(tmp_path, capsys, monkeypatch):
    def interrupted(recipe, out, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(depth_recipes.cli, "run_recipe", interrupted)
    assert main(["run", "supervised", "--out", str(tmp_path / "run"), *T]) == 130
    assert "interrupted; the same command resumes" in capsys.readouterr().err


@pytest.mark.parametrize("call, message", [
    (lambda: create_recipe("supervised", overrides="train.epochs=3"), "expected a list of key=value strings"),
    (lambda: create_recipe(None), "Invalid recipe name: None"),
    (lambda: create_recipe("supervised", overrides=[None]), "Invalid override None"),
    (lambda: create_recipe("supervised", overrides={"model": {"foo": 1}}), "Unknown config key 'model.foo'"),
])
def test_python_api_bad_input_is_a_config_error(call, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        call()


def test_none_overrides_are_no_overrides():
    assert create_recipe("supervised", overrides=None).config == create_recipe("supervised").config
