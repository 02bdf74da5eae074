"""Faults, second round: diverged or unfinished runs used as sources (NeRF depth, point clouds),
files validated on the way back in (naming the file and the field), a deleted config.yaml put
back from the weights, errors that name the path given, and the CLI's line between the user's
errors (one line, exit 2) and bugs (a traceback with its cause)."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from depth_recipes.cli import main
from depth_recipes.training import RunFolder
from depth_recipes.training.run_folder import DamagedFileError, RunFolderError, state_digest

NERF = ["--scene", "replica:15", "--train-views", "2", "--test-views", "1", "--size", "10", "12", "--steps", "2",
        "--device", "cpu"]


def poison(folder: Path, *, finished: bool) -> Path:
    """NaN in every float tensor of the run's weights (finished) or its checkpoint's model
    (unfinished), with the digests a diverged run writes for them (so the files are intact)."""
    run = RunFolder(folder)
    if finished:
        with safe_open(str(run.weights), "pt") as f:
            stored = json.loads(f.metadata()["run"])
        tensors = {k: v.fill_(float("nan")) if v.is_floating_point() else v
                   for k, v in load_file(str(run.weights)).items()}
        stored["digest"] = state_digest(tensors)
        save_file(tensors, str(run.weights), {"run": json.dumps(stored, sort_keys=True)})
    else:
        run.weights.unlink()
        run.results.unlink()
        state = torch.load(run.checkpoint, weights_only=True)
        state.pop("digest", None)
        for value in state["model"].values():
            if value.is_floating_point():
                value.fill_(float("nan"))
        run.save_checkpoint(state)
    return folder


def unfinished(folder: Path) -> Path:
    RunFolder(folder).weights.unlink()
    RunFolder(folder).results.unlink()
    return folder


def one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith(f"depth-recipes {command}: error: "), err
    return err[-1]


# ---- diverged or unfinished runs as sources --------------------------------------------------
@pytest.mark.parametrize("finished", [True, False], ids=["finished", "unfinished"])
def test_nerf_refuses_a_diverged_run_as_depth_source(tiny_run_copy, tmp_path, capsys, finished):
    run = poison(tiny_run_copy("supervised"), finished=finished)
    out = tmp_path / "nerf"
    assert main(["nerf", "--out", str(out), "--depth", "gt", str(run), *NERF]) == 2
    line = one_error_line(capsys, "nerf")
    assert "non-finite depth" in line and run.name in line
    assert not list(out.glob("variants/*/result.json"))  # refused before any variant trained


def test_nerf_says_when_it_uses_a_checkpoint(tiny_run_copy, tmp_path, capsys):
    run = unfinished(tiny_run_copy("supervised"))
    out = tmp_path / "nerf"
    assert main(["nerf", "--out", str(out), "--depth", str(run), *NERF]) == 0
    err = capsys.readouterr().err
    assert f"note: {run} is unfinished: its latest checkpoint (checkpoint.pt) gives the depth" in err
    result = json.loads((out / "variants" / run.name / "result.json").read_text())
    assert result["depth_weights"] == "checkpoint.pt" and result["supervised_fraction"] > 0


@pytest.mark.parametrize("finished", [True, False], ids=["finished", "unfinished"])
def test_export_refuses_a_diverged_run(tiny_run_copy, tmp_path, capsys, finished):
    run = poison(tiny_run_copy("supervised"), finished=finished)
    out = tmp_path / "cloud.ply"
    assert main(["export-pointcloud", str(run), "--data", "synthetic/va", "--out", str(out)]) == 2
    assert "non-finite depth" in one_error_line(capsys, "export-pointcloud") and not out.exists()


def test_export_says_when_it_uses_a_checkpoint(tiny_run_copy, tmp_path, capsys):
    run = unfinished(tiny_run_copy("supervised"))
    out = tmp_path / "cloud.ply"
    assert main(["export-pointcloud", str(run), "--data", "synthetic/va", "--out", str(out)]) == 0
    assert "is unfinished: scoring its latest checkpoint (checkpoint.pt)" in capsys.readouterr().err
    assert out.is_file()


def test_export_of_no_points_is_refused(tiny_run, tmp_path, capsys, monkeypatch):
    """A model whose depth is nowhere positive (a user's model.factory could be one) gives no point."""
    import depth_recipes.cli

    monkeypatch.setattr(depth_recipes.cli, "predict", lambda model, image, size: torch.zeros(1, 1, *image.shape[-2:]))
    out = tmp_path / "cloud.ply"
    assert main(["export-pointcloud", str(tiny_run("supervised")), "--data", "synthetic/va", "--out", str(out)]) == 2
    assert "no valid depth" in one_error_line(capsys, "export-pointcloud") and not out.exists()


# ---- files read back are validated -----------------------------------------------------------
def test_the_tiny_runs_files_pass_their_checks(tiny_run):
    folder = RunFolder(tiny_run("supervised"))
    assert folder.read_metrics() and folder.read_machines()


@pytest.mark.parametrize("row, field", [
    ('[1, 2]', "line 2 is not an object"),
    ('{"epoch": 0, "step": 1, "loss": 0.5}', "line 2 has no 'stage'"),
    ('{"stage": "supervised", "epoch": 0, "step": "1", "loss": 0.5}', "line 2: step is '1', not an integer"),
    ('{"stage": "supervised", "epoch": 0, "step": 1}', "line 2 has no 'loss'"),
    ('{"stage": "supervised", "epoch": 0, "step": 1, "loss": NaN}', "line 2 holds NaN"),
    ('{"stage": "supervised", "epoch": 0, "step": 1, "loss": 1e999}', "line 2: loss is inf, not a finite number"),
    ('{"stage": "supervised", "epoch": 0, "step": 1, "loss": "0.5"}', "line 2: loss is '0.5', not a number"),
])
def test_metrics_rows_are_checked_against_their_writer(tmp_path, row, field):
    folder = RunFolder(tmp_path)
    good = '{"stage": "supervised", "epoch": 0, "step": 1, "loss": null, "lr": 0.1, "skipped": true}\n'
    evaluated = '{"stage": "eval", "epoch": 0, "step": 1, "abs_rel/va": 0.2, "protocol/va": "cross"}\n'
    folder.metrics.write_text(good + row + "\n" + evaluated)
    with pytest.raises(DamagedFileError, match=f"metrics.jsonl {field}".replace("(", "\\(").replace("[", "\\[")):
        folder.read_metrics()
    folder.metrics.write_text(good + evaluated + row)  # a torn last row stays tolerated only if it does not parse
    if row.endswith("}") and "NaN" not in row and "1e999" not in row:
        with pytest.raises(DamagedFileError):
            folder.read_metrics()
    folder.metrics.write_text(good + evaluated + '{"stage": "sup')
    assert len(folder.read_metrics()) == 2


def test_machine_rows_are_checked_against_their_writer(tmp_path):
    folder = RunFolder(tmp_path)
    folder.machine.write_text('{"resumed": false, "threads": 2, "host": "a"}\n{"host": "b", "threads": 2}\n')
    with pytest.raises(DamagedFileError, match="machine.jsonl line 2 has no 'resumed'"):
        folder.read_machines()
    folder.machine.write_text('{"resumed": false, "threads": "two"}\n')
    with pytest.raises(DamagedFileError, match="machine.jsonl line 1: threads is 'two', not an integer"):
        folder.read_machines()
    folder.machine.write_text('{"resumed": "no"}\n')
    with pytest.raises(DamagedFileError, match="machine.jsonl line 1: resumed is 'no', not true or false"):
        folder.read_machines()


def test_grid_status_is_checked_against_its_writer(tmp_path):
    from depth_recipes.ablate.backends import CellOutcome
    from depth_recipes.ablate.status import read_status, write_status

    write_status(tmp_path, [CellOutcome("a", "failed", 1.5, "log.txt", "boom", "host")])
    assert read_status(tmp_path)["a"]["message"] == "boom"
    path = tmp_path / "status.json"
    rest = '"log": "", "message": "", "host": ""}}'
    for text, field in [("[1]", "does not hold a mapping"), ('{"a": {"cell": "a"}}', "a has no 'status'"),
                        ('{"a": {"cell": "a", "status": "done", "wall_s": 1, ' + rest, "a.status is 'done'"),
                        ('{"a": {"cell": "a", "status": "failed", "wall_s": NaN, ' + rest, "holds NaN"),
                        ("{", "cannot be read")]:
        path.write_text(text)
        with pytest.raises(DamagedFileError, match=f"status.json.*{field}"):
            read_status(tmp_path)


def test_nerf_variant_results_are_checked_on_rerun(tmp_path, capsys):
    out = tmp_path / "nerf"
    assert main(["nerf", "--out", str(out), "--depth", "gt", *NERF]) == 0
    result = out / "variants" / "gt" / "result.json"
    saved = json.loads(result.read_text())
    result.write_text(json.dumps({**saved, "psnr": "high"}))
    capsys.readouterr()
    assert main(["nerf", "--out", str(out), "--depth", "gt", *NERF]) == 2
    line = one_error_line(capsys, "nerf")
    assert str(result) in line and "psnr is 'high', not a number" in line
    result.write_text(json.dumps(saved).replace(json.dumps(saved["ssim"]), "NaN", 1))
    assert main(["nerf", "--out", str(out), "--depth", "gt", *NERF]) == 2
    assert "result.json holds NaN" in one_error_line(capsys, "nerf")
    (out / "config.json").write_text("{")
    assert main(["nerf", "--out", str(out), "--depth", "gt", *NERF]) == 2
    assert "config.json cannot be read" in one_error_line(capsys, "nerf")


# ---- a deleted config.yaml --------------------------------------------------------------------
def test_a_deleted_config_is_restored_from_the_weights(tiny_run, tiny_run_copy, capsys):
    from .tiny import TINY

    original = RunFolder(tiny_run("supervised"))
    folder = RunFolder(tiny_run_copy("supervised"))
    folder.config.unlink()
    argv = [f"{k}={json.dumps(v)}" for k, v in TINY.items()]
    assert main(["run", "supervised", "--out", str(folder.path), *argv]) == 0
    assert folder.config.read_text() == original.config.read_text()
    assert f"restored {folder.config} from model.safetensors" in capsys.readouterr().err
    folder.config.unlink()
    assert main(["eval", str(folder.path), "--data", "synthetic/va"]) == 0
    assert f"restored {folder.config} from model.safetensors" in capsys.readouterr().err
    assert folder.config.read_text() == original.config.read_text()
    # Weights without the config in their metadata (an older run), no checkpoint: say how.
    folder.config.unlink()
    folder.checkpoint.unlink()
    save_file(load_file(str(folder.weights)), str(folder.weights))
    assert main(["eval", str(folder.path), "--data", "synthetic/va"]) == 2
    line = one_error_line(capsys, "eval")
    assert "config.yaml is missing" in line and "restore config.yaml" in line


# ---- errors that name the wrong thing -----------------------------------------------------------
def test_export_into_a_directory_names_it(tiny_run, tmp_path, capsys):
    out = tmp_path / "cloud"
    out.mkdir()
    assert main(["export-pointcloud", str(tiny_run("supervised")), "--data", "synthetic/va", "--out", str(out)]) == 2
    line = one_error_line(capsys, "export-pointcloud")
    assert line.endswith(f"Is a directory: {out}") and ".tmp" not in line
    assert list(out.iterdir()) == []


def test_a_file_size_limit_names_the_file(tmp_path):
    target = tmp_path / "big.bin"
    script = textwrap.dedent(f"""
        import resource, signal
        from depth_recipes.cli import _message
        from depth_recipes.files import atomic_write_bytes
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000))
        try:
            atomic_write_bytes({str(target)!r}, b"x" * 100_000)
        except OSError as error:
            print(_message(error))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == f"File too large: {target}", done.stderr
    assert list(tmp_path.iterdir()) == []  # no temporary left behind


@pytest.mark.parametrize("wrapper", ["reptile", "accumulation"])
def test_parameters_on_the_meta_device_are_refused(wrapper):
    from reptile_opt import GradientAccumulation, ReptileOptimizer

    model = torch.nn.Linear(3, 1, device="meta")
    inner = torch.optim.SGD(model.parameters(), lr=0.1)
    with pytest.raises(ValueError, match="on the meta device"):
        ReptileOptimizer(inner, inner_steps=2) if wrapper == "reptile" else GradientAccumulation(inner, 2)


# ---- the CLI: the user's errors in one line, bugs with their traceback ----------------------------
def test_an_oserror_of_our_own_files_keeps_its_traceback(tmp_path, monkeypatch, capsys):
    import depth_recipes.cli

    monkeypatch.setattr(depth_recipes.cli, "run_demo", lambda out: open("/nonexistent-internal-folder/cache.bin"))
    with pytest.raises(FileNotFoundError, match="nonexistent-internal-folder"):
        main(["demo", "--out", str(tmp_path / "demo")])

    def about_out(out):
        raise PermissionError(errno.EACCES, "Permission denied", str(Path(out) / "report.html"))

    monkeypatch.setattr(depth_recipes.cli, "run_demo", about_out)
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 2
    assert one_error_line(capsys, "demo").endswith(f"Permission denied: {tmp_path / 'demo' / 'report.html'}")

    def full(out):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(depth_recipes.cli, "run_demo", full)
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 2  # the machine's, not a bug
    assert one_error_line(capsys, "demo").endswith("No space left on device")


def test_a_bug_in_cell_outcome_is_not_hidden(tmp_path, monkeypatch):
    """The Ray backend turns a lost task into a failed cell, but a bug in reading the outcome raises."""
    import types

    from depth_recipes.ablate import backends, parse_grid

    class RayError(Exception):
        pass

    fake = types.SimpleNamespace(
        is_initialized=lambda: True, exceptions=types.SimpleNamespace(RayError=RayError),
        remote=lambda **_: lambda fn: types.SimpleNamespace(remote=lambda spec, command: spec["folder"]),
        wait=lambda refs, num_returns: (refs[:1], refs[1:]), get=lambda ref: {"returncode": 0, "wall_s": 0.0},
        cancel=lambda ref, force: None)
    monkeypatch.setitem(sys.modules, "ray", fake)
    grid = parse_grid({"methods": ["supervised"], "encoders": ["test_resnet"], "train": ["synthetic/replica"],
                       "test": ["synthetic/va"], "seeds": [0]})

    def buggy(cell, out, result):
        raise KeyError("a bug")

    monkeypatch.setattr(backends, "cell_outcome", buggy)
    with pytest.raises(KeyError, match="a bug"):
        backends.RayBackend().run(grid.cells, tmp_path, lambda outcome: None)

    def lost(ref):
        raise RayError("node died")

    monkeypatch.setattr(fake, "get", lost)
    outcomes = []
    backends.RayBackend().run(grid.cells, tmp_path, outcomes.append)
    assert outcomes[0].status == "failed" and "Ray task failed: node died" in outcomes[0].message


def test_typed_errors_keep_their_cause(tmp_path):
    folder = RunFolder(tmp_path)
    folder.checkpoint.write_bytes(b"garbage")
    with pytest.raises(DamagedFileError) as caught:
        folder.load_checkpoint()
    assert caught.value.__cause__ is not None
    with pytest.raises(RunFolderError):  # DamagedFileError is a RunFolderError: one line in the CLI
        raise caught.value


def test_the_meta_device_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "never-made"
    assert main(["run", "supervised", "--out", str(out), "device=meta", "model.encoder=test_resnet"]) == 2
    assert "Invalid device: 'meta' (the meta device holds no data" in one_error_line(capsys, "run")
    assert not out.exists()


def test_nerf_results_of_several_folders_are_checked(tmp_path):
    from depth_recipes.nerf import load_results

    (tmp_path / "s0").mkdir()
    path = tmp_path / "s0" / "results.json"
    path.write_text('{"gt": {"psnr": NaN}}')
    with pytest.raises(DamagedFileError, match="results.json holds NaN"):
        load_results([tmp_path / "s0"])
    path.write_text('{"gt": {"psnr": 1e999}}')
    with pytest.raises(DamagedFileError, match="results.json: gt: psnr is inf, not a finite number"):
        load_results([tmp_path / "s0"])
    path.write_text('{"gt": [1]}')
    with pytest.raises(DamagedFileError, match="results.json: gt is not an object"):
        load_results([tmp_path / "s0"])
