"""Run folders under a hostile user: who owns a folder, finished runs never retrained over their
weights, skipped updates recorded, metrics.jsonl's rows checked for continuity on resume."""

from __future__ import annotations

import contextlib
import fcntl
import json
import shutil

import pytest
import torch

from depth_recipes.cli import main
from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import create_recipe
from depth_recipes.training import RunFolder
from depth_recipes.training.run_folder import (
    LOCK_NAME,
    MAX_SKIPPED_SHARE,
    SKIPPED_FIELD,
    RunFolderError,
    SkippedUpdatesError,
)

from .tiny import TINY

pytestmark = pytest.mark.xdist_group("run_folder_faults")  # its module fixture is built once

SMALL = {**TINY, "data.train_limit": 8, "data.test_limit": 2}


def run(out, name="supervised", **overrides):
    return run_recipe(create_recipe(name, overrides={**SMALL, **overrides}), out, progress=False)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny supervised run without its checkpoint (keep_checkpoint=false)."""
    out = tmp_path_factory.mktemp("run_folder_faults") / "run"
    run(out, keep_checkpoint=False)
    return RunFolder(out)


def test_a_refused_run_removes_nothing_of_the_run_that_holds_the_lock(tmp_path, monkeypatch):
    """Two runs start on one fresh folder a moment apart: the one that finds the folder gone
    before its lock, then loses the lock, leaves the winner's folder and files alone."""
    out = tmp_path / "run"
    original = RunFolder.lock
    held: list = []

    @contextlib.contextmanager
    def winner_first(self):  # the other run creates the folder and takes its lock first
        self.path.mkdir(parents=True)
        handle = open(self.path / LOCK_NAME, "a+")
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.append(handle)
        (self.path / "checkpoint.pt").write_bytes(b"the winner's")
        with original(self):
            yield

    monkeypatch.setattr(RunFolder, "lock", winner_first)
    with pytest.raises(RunFolderError, match="is in use by another run"):
        run(out)
    assert (out / "checkpoint.pt").read_bytes() == b"the winner's"
    held[0].close()


def test_a_failed_start_in_a_folder_it_created_leaves_no_folder(tmp_path):
    with pytest.raises(Exception, match="make no full update"):
        run(tmp_path / "run", **{"train.batch_size": 64})
    assert not (tmp_path / "run").exists()


def test_a_finished_run_without_results_is_rescored_from_its_weights(finished, tmp_path, monkeypatch):
    """keep_checkpoint=false and results.json deleted: the weights (digest and config checked)
    are scored again; nothing retrains over them."""
    from depth_recipes.training.trainer import Trainer

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(Trainer, "_run_stage", no_training)
    out = tmp_path / "run"
    shutil.copytree(finished.path, out)
    folder = RunFolder(out)
    weights, rows = folder.weights.read_bytes(), folder.metrics.read_text()
    folder.results.unlink()
    assert run(out, keep_checkpoint=False) == finished.read_results()
    assert folder.weights.read_bytes() == weights and folder.metrics.read_text() == rows
    assert not folder.checkpoint.exists()


def test_damaged_weights_without_results_are_refused_not_retrained(finished, tmp_path):
    """The weights fail their digest: refused, naming the file, and left as they are."""
    out = tmp_path / "run"
    shutil.copytree(finished.path, out)
    folder = RunFolder(out)
    folder.results.unlink()
    data = bytearray(folder.weights.read_bytes())
    data[-8:] = bytes(8 * [7])  # the last tensor's bytes: it parses, and fails its digest
    folder.weights.write_bytes(bytes(data))
    with pytest.raises(RunFolderError, match="do not match its digest"):
        run(out, keep_checkpoint=False)
    assert folder.weights.read_bytes() == bytes(data) and not folder.results.exists()


class NanImages(torch.utils.data.Dataset):
    """The training images whose index is in ``poisoned`` are NaN: every update drawing one is skipped."""

    def __init__(self, dataset, poisoned):
        self.dataset, self.poisoned = dataset, poisoned

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        item = self.dataset[index]
        return {**item, "image": torch.full_like(item["image"], float("nan"))} if index in self.poisoned else item


def poison(monkeypatch, poisoned):
    import depth_recipes.training.trainer as trainer

    create = trainer.create_train_dataset
    monkeypatch.setattr(trainer, "create_train_dataset", lambda config: NanImages(create(config), poisoned))


def test_results_record_the_share_of_skipped_updates(finished, tmp_path, monkeypatch):
    assert all(metrics[SKIPPED_FIELD] == 0.0 for metrics in finished.read_results().values())
    poison(monkeypatch, {5})  # one of the two updates (8 images, batches of 4) draws it
    results = run(tmp_path / "run", on_nonfinite="skip")
    assert [m[SKIPPED_FIELD] for m in results.values()] == [0.5] and MAX_SKIPPED_SHARE == 0.5


def test_a_run_whose_every_update_was_skipped_fails_and_is_not_scored(tmp_path, monkeypatch, capsys):
    poison(monkeypatch, set(range(8)))
    out = tmp_path / "run"
    with pytest.raises(SkippedUpdatesError, match="2 of 2 updates were skipped"):
        run(out, on_nonfinite="skip")
    folder = RunFolder(out)
    assert not folder.results.exists() and not folder.weights.exists()
    args = [f"{k}={json.dumps(v)}" for k, v in {**SMALL, "on_nonfinite": "skip"}.items()]
    capsys.readouterr()  # the first run's log lines (where an earlier main() set up logging)
    assert main(["run", "supervised", "--out", str(out), *args]) == 2  # the resume says it again, in one line
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 of 2 updates were skipped" in err[0]


# ---- the folder's path ----------------------------------------------------------------------------
@pytest.mark.parametrize("where, error", [("file", "File exists"), ("file/run", "Not a directory")])
def test_an_out_that_is_a_file_or_under_one_is_named(tmp_path, where, error):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OSError, match=error) as raised:
        with RunFolder(tmp_path / where).lock():
            pass
    assert raised.value.filename == str(tmp_path / where)
    assert (tmp_path / "file").read_text() == "x"


# ---- metrics.jsonl on resume ----------------------------------------------------------------------
def interrupted(tmp_path, monkeypatch, name="meta_init", saves=3):
    """A run stopped like a kill between appending its rows and writing its next checkpoint: the
    checkpoint counts ``saves`` checkpoints' rows (meta_init: the two meta updates, then the stage
    boundary), metrics.jsonl holds one update's more."""
    original, calls = RunFolder.save_checkpoint, []

    def save(self, state):
        calls.append(state["metrics_lines"])
        if len(calls) > saves:
            raise KeyboardInterrupt
        original(self, state)

    monkeypatch.setattr(RunFolder, "save_checkpoint", save)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run(out, name, checkpoint_every=1)
    monkeypatch.setattr(RunFolder, "save_checkpoint", original)
    folder = RunFolder(out)
    lines = folder.metrics.read_text().splitlines()
    assert len(lines) == calls[-1] > calls[saves - 1]  # rows beyond the checkpoint's count
    return out, lines


def test_a_row_deleted_before_the_checkpoint_is_refused_on_resume(tmp_path, monkeypatch):
    """The count alone passes ("at least N rows") and the resume would keep a supervised row in
    the meta row's place: the checkpoint's digest of its rows refuses it."""
    out, lines = interrupted(tmp_path, monkeypatch)
    (out / "metrics.jsonl").write_text("".join(line + "\n" for i, line in enumerate(lines) if i != 0))
    with pytest.raises(RunFolderError, match="metrics.jsonl's first 2 rows are not the ones checkpoint.pt was "
                                             "written after"):
        run(out, "meta_init", checkpoint_every=1)
    assert (out / "metrics.jsonl").read_text().splitlines() == lines[1:]  # left as it was


def test_a_doubled_row_is_named_by_its_line(tmp_path, monkeypatch):
    out, lines = interrupted(tmp_path, monkeypatch)
    (out / "metrics.jsonl").write_text("".join(line + "\n" for line in [lines[0], *lines]))
    with pytest.raises(RunFolderError, match=r"line 2 \(stage meta\) is step (\d+) after step \1"):
        run(out, "meta_init", checkpoint_every=1)


def test_an_intact_interrupted_run_resumes_as_an_uninterrupted_one(tmp_path, monkeypatch):
    out, _ = interrupted(tmp_path, monkeypatch)
    run(out, "meta_init", checkpoint_every=1)
    whole = tmp_path / "whole"
    run(whole, "meta_init", checkpoint_every=1)
    assert (out / "metrics.jsonl").read_text() == (whole / "metrics.jsonl").read_text()


# ---- every reader of a run's weights checks their digest ------------------------------------------
def damaged_copy(finished, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished.path, out)
    data = bytearray((out / "model.safetensors").read_bytes())
    data[-8:] = bytes(8 * [7])  # the last tensor's bytes: it parses, and fails its digest
    (out / "model.safetensors").write_bytes(bytes(data))
    return out


def test_load_weights_refuses_weights_that_fail_their_digest(finished, tmp_path):
    from depth_recipes.training import build_model, load_weights
    from depth_recipes.training.run_folder import WeightsFileError

    model = build_model(finished.saved_config())
    load_weights(model, finished.weights)  # intact: loads
    out = damaged_copy(finished, tmp_path)
    with pytest.raises(WeightsFileError, match="model.safetensors is damaged: its contents do not match the digest"):
        load_weights(model, out / "model.safetensors")


def test_load_weights_refuses_a_checkpoint_that_fails_its_digest(tmp_path, monkeypatch):
    from depth_recipes.training import build_model, load_weights
    from depth_recipes.training.run_folder import WeightsFileError

    out, _ = interrupted(tmp_path, monkeypatch)
    model = build_model(RunFolder(out).saved_config())
    load_weights(model, out / "checkpoint.pt")
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    next(iter(state["model"].values())).add_(1.0)
    torch.save(state, out / "checkpoint.pt")
    with pytest.raises(WeightsFileError, match="checkpoint.pt is damaged"):
        load_weights(model, out / "checkpoint.pt")


@pytest.mark.parametrize("target", ["folder", "file"])
def test_eval_and_export_refuse_weights_that_fail_their_digest(finished, tmp_path, capsys, target):
    out = damaged_copy(finished, tmp_path)
    run_arg = str(out if target == "folder" else out / "model.safetensors")
    for command in (["eval", run_arg, "--data", "synthetic/va"],
                    ["export-pointcloud", run_arg, "--data", "synthetic/va", "--out", str(tmp_path / "p.ply")]):
        assert main(command) == 2
        err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("note: ")]
        assert len(err) == 1 and "model.safetensors is damaged" in err[0], err
    assert not (tmp_path / "p.ply").exists()


def test_a_read_only_folder_without_config_yaml_names_config_yaml(finished, tmp_path, monkeypatch, capsys):
    """eval of a folder whose config.yaml is gone, in a folder it cannot write: the error names
    config.yaml and the fix, not the temporary file of the write that failed."""
    import depth_recipes.training.run_folder as run_folder

    out = tmp_path / "run"
    shutil.copytree(finished.path, out)
    (out / "config.yaml").unlink()

    def read_only(path, text):  # what a write into a read-only folder raises (root ignores chmod)
        raise PermissionError(13, "Permission denied", str(out / ".config.yaml.x1y2.tmp"))

    monkeypatch.setattr(run_folder, "atomic_write_text", read_only)
    assert main(["eval", str(out), "--data", "synthetic/va"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ".tmp" not in err[0], err
    assert f"{out / 'config.yaml'} is missing and cannot be put back from model.safetensors (Permission denied)" \
        in err[0]


def test_a_damaged_results_json_beside_intact_weights_is_scored_again(finished, tmp_path, capsys):
    """A null metric (a run never writes one) without a checkpoint: results.json is scored again
    from the digest-checked weights, saying so, instead of a TypeError in the results table."""
    out = tmp_path / "run"
    shutil.copytree(finished.path, out)
    results = json.loads((out / "results.json").read_text())
    results["synthetic/va"]["abs_rel"] = None
    (out / "results.json").write_text(json.dumps(results))
    weights = (out / "model.safetensors").read_bytes()
    args = [f"{k}={json.dumps(v)}" for k, v in {**SMALL, "keep_checkpoint": False}.items()]
    assert main(["run", "supervised", "--out", str(out), *args]) == 0
    err = capsys.readouterr().err
    assert f"{out / 'results.json'}: synthetic/va.abs_rel is null, which a run never writes" in err
    assert "scoring its model.safetensors again (its digest and config match); nothing is trained" in err
    assert RunFolder(out).read_results() == finished.read_results()
    assert (out / "model.safetensors").read_bytes() == weights


def test_read_results_names_a_null_metric(tmp_path):
    folder = RunFolder(tmp_path)
    folder.results.write_text(json.dumps({"synthetic/va": {"abs_rel": None}}))
    with pytest.raises(RunFolderError, match=r"synthetic/va.abs_rel is null, which a run never writes"):
        folder.read_results()
