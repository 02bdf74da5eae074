"""Configs under a hostile user: what `run` would refuse, `show` refuses too, in one line, before
anything trains; values the config records are values the run applies."""

from __future__ import annotations

import json

import pytest

from depth_recipes.cli import main
from depth_recipes.recipes import ConfigError, create_recipe
from depth_recipes.recipes.config import config_to_yaml

from .tiny import TINY


def shown(capsys, *args: str) -> tuple[int, str]:
    """`depth-recipes show ARGS`: the exit status and its one stderr line ('' where none)."""
    status = main(["show", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) <= 1, err
    return status, err[0] if err else ""


@pytest.mark.parametrize("size", ["[1,1]", "[1,64]", "[7,32]"])
def test_image_sizes_whose_metrics_degenerate_are_refused(capsys, size):
    status, line = shown(capsys, "supervised", f"data.size={size}")
    assert status == 2 and "Invalid data.size" in line and "at least 8" in line


def test_the_smallest_image_size_is_accepted():
    assert create_recipe("supervised", **{"data.size": [8, 8]}).config.data.size == [8, 8]


def test_a_test_set_named_twice_is_refused(capsys):
    status, line = shown(capsys, "supervised", "data.test=[synthetic/va,synthetic/nyu,synthetic/va]")
    assert status == 2 and line.endswith("Invalid data.test: synthetic/va is named twice (each test set once)")


def test_negative_grad_accum_epochs_are_refused(capsys):
    status, line = shown(capsys, "grad_accum", "grad_accum.epochs=-3")
    assert status == 2 and "Invalid grad_accum.epochs: -3 (must be ≥ 0)" in line


@pytest.mark.parametrize("overrides, message", [
    (["model.min_depth=5", "model.max_depth=1"], "Invalid model.min_depth: 5.0 is not below model.max_depth 1.0"),
    (["model.min_depth=0"], "Invalid model.min_depth: 0.0"),
    (["model.init_depth=20", "model.max_depth=10"], "Invalid model.init_depth: 20.0"),
    (["device=tpu"], "Invalid device: 'tpu' (valid: auto, cpu, cuda, cuda:N, mps)"),
    (["device=meta"], "Invalid device: 'meta'"),
])
def test_show_refuses_what_run_refuses(capsys, overrides, message):
    status, line = shown(capsys, "supervised", *overrides)
    assert status == 2 and message in line


@pytest.mark.parametrize("key, value", [("meta.augment", "true"), ("meta.discard_bn_stats", "true"),
                                        ("meta.mode", "fresh")])
def test_maml_refuses_the_meta_keys_it_does_not_apply(capsys, key, value):
    status, line = shown(capsys, "maml", f"{key}={value}")
    assert status == 2 and f"Invalid {key}" in line and "recipe maml does not apply it" in line


def test_maml_with_the_authors_preset_names_the_preset(capsys):
    status, line = shown(capsys, "maml", "preset=authors")
    assert status == 2 and "recipe maml does not apply it" in line and "preset=authors" in line


def test_a_typo_in_the_options_of_a_dataset_the_run_does_not_use_is_refused_at_once(capsys):
    status, line = shown(capsys, "supervised", "data.train=synthetic/replica", "data.test=[synthetic/va]",
                         "data.options={synthetic/nyu: {views_per_enviroment: 3}}")
    assert status == 2 and "data.options.synthetic/nyu" in line and "views_per_enviroment" in line
    assert "views_per_environment" in line  # the close match


def test_the_options_of_a_real_dataset_are_checked_against_its_loader(capsys):
    status, line = shown(capsys, "supervised", "data.options={folder: {depth_scal: 0.001}}")
    assert status == 2 and "data.options.folder" in line and "depth_scale" in line
    assert create_recipe("supervised", **{"data.options": {"folder": {"depth_scale": 0.001}}})


@pytest.mark.parametrize("args, message", [
    ("{depth:2}", "'depth:2'"),  # YAML: the key "depth:2" with no value, which timm drops
    ("{depth: null}", "null"),
    ("{img_size: [64, 64]}", "img_size: data.size sets it"),
    ("{num_classes: 10}", "num_classes: model.decoder=dpt"),
    ("{depthh: 2}", "key 'depthh': test_vit (timm VisionTransformer) takes no such argument; did you mean 'depth'?"),
    ("{depth: 0}", "Invalid model.encoder_args.depth: 0"),
])
def test_encoder_args_timm_would_drop_or_replace_are_refused(capsys, args, message):
    status, line = shown(capsys, "supervised", "model.decoder=dpt", "model.encoder=test_vit",
                         f"model.encoder_args={args}")
    assert status == 2 and "model.encoder_args" in line and message in line


def test_encoder_args_the_encoder_takes_are_accepted():
    config = create_recipe("supervised", **{"model.decoder": "dpt", "model.encoder": "test_vit",
                                            "model.encoder_args": {"depth": 2, "drop_path_rate": 0.1}}).config
    assert config.model.encoder_args == {"depth": 2, "drop_path_rate": 0.1}


def test_a_run_config_with_another_encoder_derives_that_encoders_values(tmp_path):
    """`--config RUN/config.yaml model.encoder=…`: the values config.yaml holds because they were
    derived from the old encoder or dataset (inner_lr, max_depth) are derived again; values the
    user had set stay."""
    saved = tmp_path / "config.yaml"
    saved.write_text(config_to_yaml(create_recipe("meta_init", **{"model.encoder": "convnext_atto"}).config))
    moved = create_recipe("meta_init", config_file=saved, **{"model.encoder": "resnet18",
                                                              "data.train": "synthetic/hypersim"}).config
    assert moved.meta.inner_lr == 1e-3 and moved.model.max_depth == 20.0
    tuned = tmp_path / "tuned.yaml"
    tuned.write_text(config_to_yaml(create_recipe("meta_init", **{"model.encoder": "convnext_atto",
                                                                  "meta.inner_lr": 0.01}).config))
    assert create_recipe("meta_init", config_file=tuned, **{"model.encoder": "resnet18"}).config.meta.inner_lr == 0.01


def test_the_tiny_config_still_resolves():
    assert create_recipe("maml", overrides=TINY).config.meta.mode == "same"
    with pytest.raises(ConfigError):
        create_recipe("supervised", overrides={**TINY, "data.size": [4, 32]})
    json.dumps(TINY)


def test_maml_with_a_batch_it_cannot_halve_is_refused_at_show(capsys):
    status, line = shown(capsys, "maml", "meta.batch_size=1")
    assert status == 2 and "Invalid meta.batch_size: 1 (maml splits each batch into a support and a query half" in line


@pytest.mark.parametrize("recipe, overrides, key", [
    ("supervised", {"train.batch_size": 1}, "train.batch_size=1 at data.size=[32, 32]"),
    ("maml", {"meta.batch_size": 3}, "meta.batch_size=3 (maml trains on its support and query halves)"),
])
def test_a_batch_that_leaves_batchnorm_one_value_is_named(tmp_path, capsys, recipe, overrides, key):
    args = [f"{k}={json.dumps(v)}" for k, v in {**TINY, "data.train_limit": 8, "data.test_limit": 2,
                                                  **overrides}.items()]
    assert main(["run", recipe, "--out", str(tmp_path / "run"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0] and "gives BatchNorm a single value per channel" in err[0], err


@pytest.mark.parametrize("text, message", [
    ("model:\n  encoder: resnet18\n  encoder: resnet34\n",
     "found duplicate key encoder at line 3, column 3 (while constructing a mapping from line 2)"),
    ("model:\n  encoder: [resnet18\ndata:\n  size: 3\n",
     "did not find expected ',' or ']' at line 3, column 5 (while parsing a flow sequence from line 2)"),
])
def test_a_yaml_error_names_the_problem_and_its_line(tmp_path, capsys, text, message):
    (tmp_path / "config.yaml").write_text(text)
    status, line = shown(capsys, "supervised", "--config", str(tmp_path / "config.yaml"))
    assert status == 2 and line.endswith(f"Could not parse {tmp_path / 'config.yaml'}: {message}")


def test_an_override_mapping_without_spaces_says_yaml_needs_them(capsys):
    status, line = shown(capsys, "supervised", "data.options={synthetic/replica:{environments:3}}")
    assert status == 2 and "found unexpected ':' at line 1, column 19" in line
    assert "YAML needs a space after each ':' of a mapping: {a: 1}" in line


@pytest.mark.parametrize("override, message", [
    ("model.encoder=resnet1800", "Invalid model.encoder: Unknown encoder 'resnet1800'; close timm names: ['resnet18'"),
    ("model.factory=no_such_package_xyz.nets:build",
     "Invalid model.factory=no_such_package_xyz.nets:build: cannot import no_such_package_xyz.nets"),
    ("model.factory=examples.own_model:missing", "examples.own_model has no 'missing'"),
])
def test_show_refuses_a_model_run_could_not_build(capsys, override, message):
    status, line = shown(capsys, "supervised", override)
    assert status == 2 and message in line
