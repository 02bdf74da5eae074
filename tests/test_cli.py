"""The depth-recipes CLI: every command, its help, and one clear line for bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from plyfile import PlyData

import depth_recipes.cli
from depth_recipes.cli import main
from depth_recipes.demo import _gate_line, run_demo

from .tiny import TINY

pytestmark = pytest.mark.xdist_group("cli")  # its module fixture is built once: one worker runs it

TINY_ARGS = ["model.encoder=test_resnet", "data.train=synthetic/replica", "data.test=[synthetic/va]",
             "data.size=[32,32]", "device=cpu",
             "data.options={synthetic/replica: {environments: 3, views_per_environment: 8}, "
             "synthetic/va: {environments: 2, views_per_environment: 3}}",
             "meta.epochs=1", "meta.batch_size=4", "meta.inner_steps=2", "train.epochs=1", "train.batch_size=4"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    assert main(["run", "meta_init", "--out", str(out), *TINY_ARGS]) == 0
    return out


def error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_list_and_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "depth_recipes", "list"], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert [line.split()[0] for line in out] == ["supervised", "meta_only", "meta_init", "pretrain", "grad_accum",
                                                 "maml"]
    assert all(len(line.split(maxsplit=1)) == 2 for line in out)


@pytest.mark.parametrize("command", ["run", "show", "eval", "demo", "export-pointcloud"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: depth-recipes " + command in capsys.readouterr().out


def test_show_prints_resolved_yaml(capsys):
    assert main(["show", "meta_init", "model.encoder=convnext_atto", "data.size=[64,64]"]) == 0
    out = capsys.readouterr().out
    assert "recipe: meta_init" in out and "inner_lr: 0.0005" in out and "- 64" in out


@pytest.mark.parametrize("argv, message", [
    (["show", "meta-init"], "Unknown recipe 'meta-init' (did you mean 'meta_init'?); valid: supervised"),
    (["show", "supervised", "train.epoch=3"], "Unknown config key 'train.epoch'; did you mean train.epochs"),
    (["show", "supervised", "train.epochs=three"], "Invalid value for train.epochs"),
    (["show", "supervised", "data.test=[synthetic/moon]"], "Unknown dataset 'synthetic/moon'; valid:"),
    (["show", "supervised", "epochs"], "Invalid override 'epochs': expected key=value"),
    (["run", "supervised", "--config", "/nonexistent.yaml", "--out", "/tmp/x"], "Config file not found"),
])
def test_bad_input_exits_2_with_one_line(argv, message, capsys):
    assert main(argv) == 2
    line = error_line(capsys)
    assert line.startswith(f"depth-recipes {argv[0]}: error: ") and message in line


@pytest.mark.slow
def test_run_folder_of_another_recipe(run_dir, capsys):
    assert main(["run", "supervised", "--out", str(run_dir), *TINY_ARGS]) == 2
    assert "holds a run of recipe 'meta_init'" in error_line(capsys)


@pytest.mark.slow
def test_rerun_of_finished_folder_says_where_results_are(run_dir, capsys):
    assert main(["run", "meta_init", "--out", str(run_dir), *TINY_ARGS]) == 0
    assert "is finished: nothing to train; results in" in capsys.readouterr().out


@pytest.mark.slow
def test_eval_run_folder_and_weights_file(run_dir, capsys):
    assert main(["eval", str(run_dir), "--data", "synthetic/va", "--json"]) == 0
    from_folder = json.loads(capsys.readouterr().out)
    recorded = json.loads((run_dir / "results.json").read_text())  # eval scores: the training's share is the run's
    assert from_folder == {t: {k: v for k, v in m.items() if k != "skipped_updates"} for t, m in recorded.items()}
    weights = run_dir / "model.safetensors"
    nyu_options = "data.options={synthetic/nyu: {environments: 2, views_per_environment: 3}}"
    assert main(["eval", str(weights), "--data", "synthetic/nyu", "--json", *TINY_ARGS, nyu_options]) == 0
    nyu = json.loads(capsys.readouterr().out)["synthetic/nyu"]
    assert nyu["protocol"] == "cross" and 0 <= nyu["delta1"] <= 1
    assert main(["eval", str(run_dir), "--data", "synthetic/va"]) == 0
    assert "| MAE (m) ↓ | AbsRel ↓ | RMSE (m) ↓ |" in capsys.readouterr().out


@pytest.mark.slow
def test_eval_errors(run_dir, tmp_path, capsys):
    assert main(["eval", str(tmp_path / "nothing"), "--data", "synthetic/va"]) == 2
    assert "No run folder or weights file" in error_line(capsys)
    assert main(["eval", str(run_dir), "--data", "imagenet"]) == 2
    assert "Unknown dataset 'imagenet'" in error_line(capsys)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a weights file")
    assert main(["eval", str(bad), "--data", "synthetic/va", *TINY_ARGS]) == 2
    assert f"Could not load weights from {bad}" in error_line(capsys)


@pytest.mark.slow
def test_export_pointcloud(run_dir, tmp_path, capsys):
    out = tmp_path / "cloud.ply"
    assert main(["export-pointcloud", str(run_dir), "--data", "synthetic/va", "--index", "2", "--out", str(out)]) == 0
    vertices = PlyData.read(str(out))["vertex"]
    assert len(vertices) == 32 * 32 and {"x", "y", "z", "red", "green", "blue"} <= set(vertices.data.dtype.names)
    assert main(["export-pointcloud", str(run_dir), "--data", "synthetic/va", "--index", "99",
                 "--out", str(out)]) == 2
    assert "Invalid --index 99" in error_line(capsys)


@pytest.mark.slow
def test_demo_writes_tables_and_a_self_contained_report(tmp_path):
    tiny = {**TINY, "data.test": ["synthetic/va", "synthetic/nyu"],
            "data.options": {**TINY["data.options"], "synthetic/nyu": {"environments": 2, "views_per_environment": 3}},
            "meta.batch_size": 4, "train.batch_size": 4}
    summary = run_demo(tmp_path, overrides=tiny, panels=2)
    for test in ("synthetic/va", "synthetic/nyu"):
        assert f"synthetic/replica → {test}" in summary
    assert "| +Meta (meta_init) vs DSL, compute-matched | 1 |" in summary  # the Δ table, one pair
    assert "constant prediction (training median)" in summary and "Learning gate" in summary
    assert "one run per method on " in summary and ", 1 thread per run." in summary  # the host it ran on
    assert "The meta stage acted" in summary and "**Verdict**: Against the compute-matched DSL" in summary
    assert (tmp_path / "tables.md").read_text().strip() == summary.strip()
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "<table>" in html and "http" not in html  # curves, 2 panels
    assert "<td>+Meta (meta_init) vs DSL</td>" in html and "<th>ΔAbsRel (%) ↓</th>" in html
    assert "Depth on synthetic/nyu" in html
    cells = {p.name.split("__")[0]: p for p in (tmp_path / "cells").iterdir()}
    assert set(cells) == {"supervised", "supervised_matched", "meta_init"}
    matched = json.loads((cells["supervised_matched"] / "results.json").read_text())
    assert "epochs: 3" in (cells["supervised_matched"] / "config.yaml").read_text()  # 1·2 + 1 (L = 2)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["DSL, compute-matched"] == matched and set(saved) == {"DSL", "DSL, compute-matched",
                                                                      "+Meta (meta_init)"}
    mtime = (cells["meta_init"] / "model.safetensors").stat().st_mtime_ns
    assert run_demo(tmp_path, overrides=tiny, panels=2) == summary  # a rerun reuses the runs
    assert (cells["meta_init"] / "model.safetensors").stat().st_mtime_ns == mtime


def test_demo_gate_line_names_each_failure_and_does_not_round_it_onto_the_gate():
    constants = {"va": {"abs_rel": 0.4}, "nyu": {"abs_rel": 0.4}}
    results = {"DSL": {"va": {"abs_rel": 0.30}, "nyu": {"abs_rel": 0.34}},
               "+Meta": {"va": {"abs_rel": 0.32}, "nyu": {"abs_rel": 0.3616}}}  # 0.75, 0.85, 0.80, 0.904
    line = _gate_line(results, constants, ["va", "nyu"])
    assert line.startswith("Learning gate FAILED") and "+Meta on nyu (0.904×)" in line and "DSL on" not in line
    results["+Meta"]["nyu"]["abs_rel"] = 0.36  # 0.900: at the gate passes
    assert _gate_line(results, constants, ["va", "nyu"]).startswith("Learning gate passed")


def test_unexpected_errors_raise_with_their_traceback(monkeypatch):
    def broken():
        raise KeyError("a bug, not bad input")

    monkeypatch.setattr(depth_recipes.cli, "list_recipes", broken)
    with pytest.raises(KeyError, match="a bug"):
        main(["list"])


def test_bad_dataset_options_exit_2_with_one_line(tmp_path, capsys):
    options = "data.options={synthetic/replica: {views_per_environment: 0}}"
    assert main(["run", "supervised", "--out", str(tmp_path / "run"), *TINY_ARGS, options]) == 2
    line = error_line(capsys)
    assert "Dataset synthetic/replica (train): Invalid views_per_environment: 0" in line
