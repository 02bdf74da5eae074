"""Run folders under faults: nothing silent (a diverged run, another run's files, damaged files
are refused, naming the file) and nothing lost (torn rows, stale temporaries, repairs)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
from pathlib import Path

import pytest
import torch

from depth_recipes.cli import main
from depth_recipes.pipeline import run_recipe
from depth_recipes.protocols import NonFinitePredictionError, evaluate, protocol_for
from depth_recipes.recipes import create_recipe
from depth_recipes.training import RunFolder, build_model, create_test_dataset
from depth_recipes.training.run_folder import DamagedFileError, RunFolderError, SkippedUpdatesError
from depth_recipes.training.stages import DivergedError

from .tiny import TINY

pytestmark = pytest.mark.xdist_group("faults")  # its module fixture is built once: one worker runs it

SMALL = {**TINY, "data.train_limit": 8, "data.test_limit": 2}
ARGS = [f"{k}={json.dumps(v)}" for k, v in SMALL.items()]


def run(out, **overrides):
    return run_recipe(create_recipe("supervised", overrides={**SMALL, **overrides}), out, progress=False)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny supervised run made through the CLI, and what it printed (stdout, stderr)."""
    out = tmp_path_factory.mktemp("faults") / "tiny-run"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        assert main(["run", "supervised", "--out", str(out), *ARGS]) == 0
    return RunFolder(out), stdout.getvalue(), stderr.getvalue()


def copy(folder: RunFolder, to: Path, *drop: str) -> RunFolder:
    shutil.copytree(folder.path, to)
    for name in drop:
        (to / name).unlink()
    return RunFolder(to)


# ---- wrong results with exit 0 -----------------------------------------------------------------
def test_a_diverged_supervised_run_raises(tmp_path):
    with pytest.raises(DivergedError, match="on_nonfinite=skip"):
        run(tmp_path / "run", **{"train.optimizer": "sgd", "train.lr": 1e12, "train.epochs": 2})
    assert RunFolder(tmp_path / "run").finished is False


def test_skip_goes_on_and_a_diverged_model_is_still_not_scored(tmp_path):
    """on_nonfinite=skip skips the non-finite updates; the weights the finite ones overflowed
    predict NaN, which evaluation refuses instead of median-scaling it into a score (or, where
    more than MAX_SKIPPED_SHARE of the updates were skipped, they are refused before it)."""
    with pytest.raises((NonFinitePredictionError, SkippedUpdatesError)):
        run(tmp_path / "run", **{"train.optimizer": "sgd", "train.lr": 1e12, "train.epochs": 2,
                                 "on_nonfinite": "skip"})
    folder = RunFolder(tmp_path / "run")
    text = folder.metrics.read_text()

    def refuse(constant):
        raise AssertionError(f"bare {constant} in metrics.jsonl")

    rows = [json.loads(line, parse_constant=refuse) for line in text.splitlines()]
    assert any(r["loss"] is None for r in rows)  # the skipped updates' non-finite losses, as null
    assert not folder.finished


def test_non_finite_values_are_written_as_null(tmp_path):
    folder = RunFolder(tmp_path)
    assert folder.append_metrics([{"loss": math.nan, "x": [math.inf, 1.0]}]) == 1
    assert folder.metrics.read_text() == '{"loss": null, "x": [null, 1.0]}\n'


def test_a_diverged_meta_stage_is_one_line_and_keeps_its_rows(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "meta_only", "--out", str(out), *ARGS, "meta.inner_lr=1e30"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("depth-recipes run: error: ReptileOptimizer: non-finite") and "lower meta.inner_lr" in line
    assert RunFolder(out).config.is_file()  # the folder stays: its rows show where it diverged


def test_evaluation_refuses_non_finite_predictions():
    config = create_recipe("supervised", overrides=SMALL).config
    model = build_model(config, init_depth=2.0)
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    with pytest.raises(NonFinitePredictionError, match="non-finite depth"):
        evaluate(model, create_test_dataset(config, "synthetic/va"), protocol_for("synthetic/replica", "synthetic/va"),
                 (32, 32))


def test_a_second_run_into_a_folder_in_use_is_refused(tmp_path):
    folder = RunFolder(tmp_path / "run")
    with folder.lock(), pytest.raises(RunFolderError, match=f"in use by another run \\(pid {os.getpid()}"):
        run(folder.path)
    assert not folder.metrics.exists()


def test_identity_travels_with_the_weights_and_the_checkpoint(finished, tmp_path):
    folder, _, _ = finished
    other = {"train.lr": 1e-3}
    no_config = copy(folder, tmp_path / "no-config", "config.yaml")
    with pytest.raises(RunFolderError, match="model.safetensors; train.lr: 0.0003 → 0.001"):
        run(no_config.path, **other)
    only_checkpoint = copy(folder, tmp_path / "only-checkpoint", "config.yaml", "results.json", "model.safetensors",
                           "metrics.jsonl")
    with pytest.raises(RunFolderError, match="checkpoint.pt; train.lr"):
        run(only_checkpoint.path, **other)
    with pytest.raises(RunFolderError, match="holds a run of recipe 'supervised' \\(checkpoint.pt\\)"):
        run_recipe(create_recipe("pretrain", overrides=SMALL), only_checkpoint.path, progress=False)
    assert run(no_config.path) == folder.read_results()  # the same config: its own results


def test_an_old_checkpoint_without_config_needs_its_config_yaml(finished, tmp_path):
    folder = copy(finished[0], tmp_path / "old", "config.yaml", "results.json", "model.safetensors")
    state = torch.load(folder.checkpoint, weights_only=True)
    del state["config"], state["digest"]
    torch.save(state, folder.checkpoint)
    with pytest.raises(RunFolderError, match="holds no config and .*config.yaml is missing"):
        run(folder.path)


# ---- damaged files -----------------------------------------------------------------------------
def test_truncated_weights_are_rewritten_from_the_final_checkpoint(finished, tmp_path):
    folder = copy(finished[0], tmp_path / "truncated")
    data = folder.weights.read_bytes()
    folder.weights.write_bytes(data[: len(data) // 2])
    assert run(folder.path) == finished[0].read_results()
    assert folder.weights.read_bytes() == data
    folder.weights.write_bytes(data[: len(data) // 2])
    folder.checkpoint.unlink()
    with pytest.raises(DamagedFileError, match="model.safetensors cannot be read"):
        run(folder.path)


def test_a_bit_flip_in_the_checkpoint_is_refused(finished, tmp_path):
    folder = copy(finished[0], tmp_path / "flipped", "results.json", "model.safetensors")
    data = bytearray(folder.checkpoint.read_bytes())
    data[len(data) // 2] ^= 0x10  # inside the model's tensors
    folder.checkpoint.write_bytes(bytes(data))
    with pytest.raises(DamagedFileError, match="checkpoint.pt"):
        run(folder.path)


@pytest.mark.parametrize("damage", ["shortened", "deleted"])
def test_lost_metrics_rows_are_refused(finished, tmp_path, damage):
    folder = copy(finished[0], tmp_path / damage, "results.json", "model.safetensors")
    if damage == "deleted":
        folder.metrics.unlink()
    else:
        folder.metrics.write_text("".join(folder.metrics.read_text().splitlines(keepends=True)[:-1]))
    with pytest.raises(RunFolderError, match="metrics.jsonl holds .* rows, but checkpoint.pt was written after"):
        run(folder.path)


def test_a_torn_last_row_is_dropped_on_resume(finished, tmp_path):
    folder = copy(finished[0], tmp_path / "torn", "results.json", "model.safetensors")
    with open(folder.metrics, "a") as f:
        f.write('{"stage": "supervised", "ep')  # what a kill mid-append leaves
    assert run(folder.path) == finished[0].read_results()
    assert folder.read_metrics() == finished[0].read_metrics()
    folder.metrics.write_text('{"a": 1}\n{"b"\n{"c": 2}\n')
    with pytest.raises(DamagedFileError, match="metrics.jsonl line 2 is not a JSON row"):
        folder.read_metrics()


def test_damaged_results_are_rewritten(finished, tmp_path):
    folder = copy(finished[0], tmp_path / "results")
    folder.results.write_text("")
    assert run(folder.path) == finished[0].read_results()


# ---- housekeeping ------------------------------------------------------------------------------
def test_stale_temporaries_are_removed_under_the_lock(finished, tmp_path):
    folder = copy(finished[0], tmp_path / "stale")
    stale = folder.path / ".checkpoint.pt.abc123.tmp"
    stale.write_bytes(b"\0" * 1024)
    run(folder.path)
    assert not stale.exists()


def test_each_process_that_trains_the_folder_is_recorded(finished, tmp_path):
    (first,) = finished[0].read_machines()
    assert first["resumed"] is False and first["cpu"] and first["threads"] >= 1 and first["device"] == "cpu"
    assert first["torch"] == torch.__version__ and first["gpu"] is None and first["time"].endswith("Z")
    folder = copy(finished[0], tmp_path / "resumed", "results.json", "model.safetensors")
    run(folder.path)  # resumes from the final checkpoint: a second process, recorded
    assert [row["resumed"] for row in folder.read_machines()] == [False, True]
    run(folder.path)  # finished: nothing trains, nothing is recorded
    assert len(folder.read_machines()) == 2
    with open(folder.machine, "a") as f:
        f.write('{"time": "2026-')  # what a kill mid-append leaves: left out, then dropped
    assert len(folder.read_machines()) == 2
    folder.record_machine({"resumed": True})
    assert [row["resumed"] for row in folder.read_machines()] == [False, True, True]
    folder.machine.write_text('{"host"\n{"host": "a"}\n')
    with pytest.raises(DamagedFileError, match="machine.jsonl line 1 is not a JSON row"):
        folder.read_machines()
    assert RunFolder(tmp_path / "never-trained").read_machines() == []


def test_files_follow_the_umask(finished):
    mask = os.umask(0o022)
    os.umask(mask)
    for path in (finished[0].weights, finished[0].checkpoint, finished[0].results, finished[0].config):
        assert path.stat().st_mode & 0o777 == 0o666 & ~mask, path


def test_keep_checkpoint_false_drops_it_at_the_end(tmp_path):
    folder = RunFolder(tmp_path / "run")
    results = run(folder.path, **{"keep_checkpoint": False, "train.epochs": 0})
    assert folder.finished and not folder.checkpoint.exists()
    assert run(folder.path, **{"keep_checkpoint": False, "train.epochs": 0}) == results


def test_a_folder_with_only_a_config_is_free(tmp_path):
    folder = RunFolder(tmp_path / "run")
    folder.path.mkdir()
    folder.write_config(create_recipe("supervised", overrides={**SMALL, "train.lr": 1.0}).config)  # a failed start
    run(folder.path, **{"train.epochs": 0})
    assert folder.finished and "lr: 0.0003" in folder.config.read_text()


# ---- the command line --------------------------------------------------------------------------
def test_run_prints_plain_progress_and_a_readable_table(finished):
    _, stdout, stderr = finished
    assert "supervised: supervised epoch 1/1, loss " in stderr and "ETA" in stderr
    assert "synthetic/va: zero-shot (median-scaled, 10 m cap), 2 images; MAE and RMSE in metres" in stdout
    assert "| tiny-run |" in stdout


def test_eval_says_what_it_scores(finished, tmp_path, capsys):
    folder = copy(finished[0], tmp_path / "unfinished", "results.json", "model.safetensors")
    assert main(["eval", str(folder.path), "--data", "synthetic/va"]) == 0
    err = capsys.readouterr().err
    assert "is unfinished: scoring its latest checkpoint (checkpoint.pt)" in err
    assert "the run's data.test_limit=2 is reused" in err


def test_weights_of_another_encoder_get_a_hint(finished, capsys):
    assert main(["eval", str(finished[0].weights), "--data", "synthetic/va", "model.encoder=resnet18",
                 "data.test_limit=1"]) == 2
    assert "pass model.encoder=NAME (the one it was trained with)" in capsys.readouterr().err


def test_ablate_prints_its_tables(tmp_path, capsys, monkeypatch):
    """The real run_grid writes tables.md and the command prints it; only the cell process is a
    stand-in (it fails at once instead of training), so the exit status is its one failed cell."""
    import functools
    import sys

    import depth_recipes.cli
    from depth_recipes.ablate import run_grid

    def failing(spec):
        return [sys.executable, "-c", "print('ConfigError: a stand-in cell'); raise SystemExit(1)"]

    monkeypatch.setattr(depth_recipes.cli, "run_grid", functools.partial(run_grid, command=failing, report_html=False))
    grid = tmp_path / "grid.yaml"
    grid.write_text("methods: [supervised]\nencoders: [test_resnet]\ntrain: [synthetic/replica]\n"
                    "test: [synthetic/va]\nseeds: [0]\n")
    assert main(["ablate", str(grid), "--out", str(tmp_path / "out")]) == 1
    printed = capsys.readouterr().out
    tables = (tmp_path / "out" / "tables.md").read_text()
    assert printed.endswith(tables) and tables.startswith(f"# {grid}\n")
    assert "0 of 1 cells finished; seeds [0]." in tables


def test_an_edited_grid_keeps_the_previous_outputs(tmp_path):
    import sys

    from depth_recipes.ablate import parse_grid, run_grid

    def grid(lr):
        return parse_grid({"methods": [{"name": "supervised", "overrides": {"train.lr": lr}}],
                           "encoders": ["test_resnet"], "train": ["synthetic/replica"], "test": ["synthetic/va"],
                           "seeds": [0], "overrides": {"data.size": [32, 32], "device": "cpu"}})

    def failing(spec):
        return [sys.executable, "-c", "raise SystemExit(1)"]

    quiet = {"log": lambda _: None, "report_html": False, "command": failing}
    run_grid(grid(1e-3), tmp_path, **quiet)
    run_grid(grid(1e-3), tmp_path, **quiet)  # the same grid: nothing moved
    assert not (tmp_path / "previous").exists()
    tables = (tmp_path / "tables.md").read_text()  # the outputs as the edit finds them (their time included)
    run_grid(grid(1e-4), tmp_path, **quiet)
    kept = tmp_path / "previous" / "1"
    assert (kept / "tables.md").read_text() == tables
    assert "0.001" in (kept / "grid.yaml").read_text() and "0.0001" in (tmp_path / "grid.yaml").read_text()


def test_export_pointcloud_into_a_missing_folder(finished, tmp_path, capsys):
    out = tmp_path / "missing" / "cloud.ply"
    assert main(["export-pointcloud", str(finished[0].path), "--data", "synthetic/va", "--out", str(out)]) == 0
    assert out.is_file() and "points to" in capsys.readouterr().out


def test_a_results_file_edited_to_hold_nan_is_refused_on_rerun(finished, tmp_path, capsys):
    """results.json is read back as its writer wrote it: a NaN (which write_results never writes)
    or a metric that is not a number is refused, naming the file and the field, instead of being
    returned as the run's results (it used to come back as 'AbsRel nan', exit 0)."""
    folder, _, _ = finished
    edited = copy(folder, tmp_path / "edited")
    results = json.loads(edited.results.read_text())
    test = next(iter(results))
    edited.results.write_text(edited.results.read_text().replace(json.dumps(results[test]["abs_rel"]), "NaN", 1))
    with pytest.raises(DamagedFileError, match="results.json holds NaN, which write_results never writes"):
        edited.read_results()
    # Rerun: the final checkpoint is there, so the run's results are written again from it (not lost).
    assert edited.checkpoint.is_file()
    assert main(["run", "supervised", "--out", str(edited.path), *ARGS]) == 0
    assert "results.json holds NaN" in capsys.readouterr().err
    assert edited.read_results() == results
    edited.results.write_text(json.dumps({test: {**results[test], "abs_rel": [0.3]}}))
    with pytest.raises(DamagedFileError, match=f"results.json: {test}.abs_rel is \\[0.3\\], not a finite number"):
        edited.read_results()
    edited.results.write_text(json.dumps({test: results[test]}).replace(json.dumps(results[test]["mae"]), "1e999"))
    with pytest.raises(DamagedFileError, match=f"{test}.mae is inf"):  # a number too large for a float
        edited.read_results()
