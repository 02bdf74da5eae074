"""Grids under a hostile user: edited grids collected over a folder, duplicate axes, damaged cell
files, cells that failed, were finished by hand or skipped their updates, threads and exit codes.

The cells run on the stub cell command of test_ablate (a script that writes a finished folder
in a fraction of a second), so nothing here trains a network."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
import torch
import yaml

from depth_recipes.ablate import GridError, load_grid, parse_grid, run_grid
from depth_recipes.ablate.backends import LocalBackend, cell_env, cell_spec, run_cell_process
from depth_recipes.cli import main
from depth_recipes.recipes import create_recipe
from depth_recipes.recipes.config import config_to_yaml

from .test_ablate import FAILING, STUB, read_csv
from .test_ablate import tiny_grid as ablate_grid

SUPERVISED = "supervised__test_resnet__synthetic-replica__seed{}"
META = "meta_init__test_resnet__synthetic-replica__seed{}"


@pytest.fixture
def cells(tmp_path):
    """``cells(failing=("meta_init",), results=None)``: a cell command for run_grid(command=...) that
    runs the stub of test_ablate, or fails at once for the recipes in ``failing``; ``results``
    (cell name → metrics update) adds keys to the stub's results.json."""
    script = tmp_path / "stub_cell.py"
    script.write_text(STUB)

    def make(failing: tuple[str, ...] = (), results: dict | None = None):
        def command(spec):
            name = Path(spec["folder"]).name
            if spec["recipe"] in failing:
                return [sys.executable, "-c", "import sys; print('RuntimeError: boom'); sys.exit(3)"]
            config = create_recipe(spec["recipe"], overrides=spec["overrides"]).config
            stub = [sys.executable, str(script), json.dumps(spec), config_to_yaml(config)]
            if results is None or name not in results:
                return stub
            extra = json.dumps(results[name])
            patch = ("import json, pathlib, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
                     f"p = pathlib.Path({spec['folder']!r}) / 'results.json'; r = json.loads(p.read_text()); "
                     f"[m.update(json.loads({extra!r})) for m in r.values()]; p.write_text(json.dumps(r))")
            return [sys.executable, "-c", patch, *stub]

        return command

    return make


def tiny_grid(**extra) -> dict:
    """test_ablate's tiny grid without depth panels (the stub's weights fit no model)."""
    return ablate_grid(panels=0, **extra)


def quiet(*_):
    return None


def write_grid(path: Path, grid: dict) -> Path:
    path.write_text(yaml.safe_dump(grid))
    return path


# ---- --collect with a grid that does not match the folder ---------------------------------------
def test_collect_with_an_edited_grid_keeps_the_old_outputs_and_names_the_mismatched_cells(cells, tmp_path, capsys):
    out = tmp_path / "out"
    grid = tiny_grid()
    run_grid(parse_grid(grid), out, log=quiet, report_html=False, command=cells())
    before = read_csv(out / "results.csv")
    assert len(before) == 4 * 2
    edited = tiny_grid(methods=[{"name": "supervised", "overrides": {"train.lr": 1e-4}}, "meta_init"])
    assert main(["ablate", str(write_grid(tmp_path / "edited.yaml", edited)), "--out", str(out), "--collect"]) == 0
    err = capsys.readouterr().err
    assert str(out / "previous" / "1") in err
    assert SUPERVISED.format(0) in err and SUPERVISED.format(1) in err and "another config" in err
    assert read_csv(out / "previous" / "1" / "results.csv") == before  # nothing lost
    assert yaml.safe_load((out / "previous" / "1" / "grid.yaml").read_text()) == grid
    assert yaml.safe_load((out / "grid.yaml").read_text()) == edited  # the grid the outputs are of now
    assert {r["recipe"] for r in read_csv(out / "results.csv")} == {"meta_init"}


def test_collect_with_a_grid_none_of_whose_cells_is_in_the_folder_is_refused(cells, tmp_path, capsys):
    out = tmp_path / "out"
    run_grid(parse_grid(tiny_grid()), out, log=quiet, report_html=False, command=cells())
    stamps = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    other = tiny_grid(overrides={**tiny_grid()["overrides"], "train": {"epochs": 2, "batch_size": 4}})
    assert main(["ablate", str(write_grid(tmp_path / "other.yaml", other)), "--out", str(out), "--collect"]) == 2
    err = capsys.readouterr().err
    assert "none of its 4 cells is finished" in err and SUPERVISED.format(0) in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == stamps
    assert not (out / "previous").exists()


# ---- the grid file ------------------------------------------------------------------------------
@pytest.mark.parametrize("change, message", [
    ({"test": ["synthetic/va", "synthetic/va"]}, "test lists 'synthetic/va' twice"),
    ({"encoders": ["test_resnet", "test_resnet"]}, "encoders lists 'test_resnet' twice"),
    ({"seeds": [0, 1, 0]}, "seeds lists 0 twice"),
    ({"train": ["synthetic/replica", "synthetic/replica"]}, "train lists 'synthetic/replica' twice"),
])
def test_an_axis_that_lists_a_value_twice_is_refused(change, message):
    with pytest.raises(GridError, match="^grid") as error:
        parse_grid({**tiny_grid(), **change})
    assert message in str(error.value)


@pytest.mark.parametrize("word", ["yes", "no", "on", "off", "Yes"])
def test_yaml_words_for_booleans_are_refused_for_error_variance(tmp_path, word):
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(tiny_grid()) + f"error_variance: {word}\n")
    with pytest.raises(GridError, match=f"error_variance must be true or false, got '{word}'"):
        load_grid(path)
    path.write_text(yaml.safe_dump(tiny_grid()) + "error_variance: true\n")
    assert load_grid(path).error_variance is True


@pytest.mark.parametrize("text, message", [
    ("name: x\nmethods: [supervised\ntest: [synthetic/va]\n",
     "expected ',' or ']', but got ':' at line 3, column 5 (while parsing a flow sequence from line 2)"),
    ("name: x\nseeds: [0]\nname: y\n", "duplicate key 'name' at line 3, column 1"),
])
def test_a_grid_files_yaml_error_names_what_and_where(tmp_path, text, message):
    path = tmp_path / "grid.yaml"
    path.write_text(text)
    with pytest.raises(GridError) as error:
        load_grid(path)
    assert str(error.value) == f"Could not parse {path}: {message}"


# ---- threads ---------------------------------------------------------------------------------
def test_cells_get_the_threads_the_affinity_mask_allows(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    assert LocalBackend(2).threads == 2
    assert LocalBackend(8).threads == 1
    assert cell_env(2)["OMP_NUM_THREADS"] == "2"


def test_a_users_omp_num_threads_is_kept(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    backend = LocalBackend(1)
    assert backend.threads == 1
    assert cell_env(backend.threads)["OMP_NUM_THREADS"] == "1"
    assert cell_env(3)["OMP_NUM_THREADS"] == "1"  # --threads sets torch's threads, not the user's variable
    assert LocalBackend(1, threads=3).threads == 3


# ---- status.json and tables.md after failures ---------------------------------------------------
def test_status_says_finished_once_a_failed_cell_was_finished_outside_the_driver(cells, tmp_path):
    grid = parse_grid(tiny_grid(seeds=[0]))
    run_grid(grid, tmp_path, log=quiet, report_html=False, command=cells(failing=("meta_init",)))
    failed = META.format(0)
    assert json.loads((tmp_path / "status.json").read_text())[failed]["status"] == "failed"
    cell = next(c for c in grid.cells if c.name == failed)
    assert run_cell_process(cell_spec(cell, tmp_path, 1), command=cells())["returncode"] == 0  # by hand
    result = run_grid(grid, tmp_path, log=quiet, report_html=False, command=cells(failing=("meta_init",)))
    assert [o.status for o in result.outcomes] == ["skipped", "skipped"] and result.exit_status == 0
    status = json.loads((tmp_path / "status.json").read_text())
    assert status[failed]["status"] != "failed" and status[failed]["message"] == ""
    assert "2 of 2 cells finished" in (tmp_path / "tables.md").read_text()


def test_tables_name_the_missing_cells_and_keep_a_method_whose_cells_all_failed(cells, tmp_path):
    grid = parse_grid(tiny_grid())
    run_grid(grid, tmp_path, log=quiet, report_html=False, command=cells(failing=("meta_init",)))
    text = (tmp_path / "tables.md").read_text()
    assert "2 of 4 cells finished" in text
    missing = next(line for line in text.splitlines() if line.startswith("Not finished (2):"))
    assert f"{META.format(0)} (failed: RuntimeError: boom)" in missing and META.format(1) in missing
    assert text.count("| meta_init | 0 |") == 2  # a row in both tables, no numbers in it
    assert text.count("| supervised | 2 |") == 2


# ---- cells that skipped updates ----------------------------------------------------------------------
def test_cells_that_skipped_too_many_updates_are_flagged_and_kept_out_of_the_tables(cells, tmp_path):
    grid = parse_grid(tiny_grid())
    flagged = {META.format(1): {"skipped_updates": 0.75}}  # results written before a run refused them
    some = {META.format(0): {"skipped_updates": 0.25}}  # within MAX_SKIPPED_SHARE: in the tables, named
    clean = {SUPERVISED.format(0): {"skipped_updates": 0.0}}
    result = run_grid(grid, tmp_path, log=quiet, report_html=True, command=cells(results={**flagged, **some, **clean}))
    statuses = {o.cell: o.status for o in result.outcomes}
    assert statuses[META.format(1)] == "flagged" and statuses[META.format(0)] == "finished"
    assert result.exit_status == 1
    status = json.loads((tmp_path / "status.json").read_text())
    assert status[META.format(1)]["status"] == "flagged" and "75 % of its updates" in status[META.format(1)]["message"]
    text = (tmp_path / "tables.md").read_text()
    assert "3 of 4 cells finished" in text
    line = next(line for line in text.splitlines() if line.startswith("Flagged (1"))
    assert META.format(1) in line and "75 %" in line
    line = next(line for line in text.splitlines() if line.startswith("Skipped updates (1"))
    assert f"{META.format(0)} (25 %)" in line
    assert text.count("| meta_init | 1 |") == 2  # the flagged seed is not in the mean
    rows = read_csv(tmp_path / "results.csv")
    assert {r["cell"]: r["skipped_updates"] for r in rows}[META.format(1)] == "0.75"
    assert {r["cell"]: r["excluded"] for r in rows} == {r["cell"]: "skipped updates" if r["cell"] == META.format(1)
                                                        else "" for r in rows}
    report = (tmp_path / "report.html").read_text()
    assert "Flagged cells" in report and META.format(1) in report and "Skipped updates" in report
    again = run_grid(grid, tmp_path, log=quiet, report_html=False, command=cells())
    assert {o.cell: o.status for o in again.outcomes}[META.format(1)] == "flagged"


# ---- damaged cell files ----------------------------------------------------------------------------
def _damage(folder: Path, name: str) -> None:
    path = folder / name
    if name == "results.json":
        path.write_text('{"synthetic/va": {"abs_rel": ')
    elif name == "model.safetensors":
        path.write_bytes(path.read_bytes()[:10])
    elif name == "digest":  # tensors that are not the ones the run stored a digest of
        from safetensors.torch import save_file

        save_file({"w": torch.ones(1)}, str(folder / "model.safetensors"),
                  {"run": json.dumps({"digest": "0" * 64, "config": None})})
    else:  # machine.jsonl: a bad line before a good one (not a torn last row)
        path.write_text('{"resumed": fa\n{"resumed": false}\n')


@pytest.mark.parametrize("name", ["results.json", "model.safetensors", "digest", "machine.jsonl"])
def test_one_damaged_cell_file_fails_that_cell_only(cells, tmp_path, name, capsys):
    grid = tiny_grid()
    run_grid(parse_grid(grid), tmp_path, log=quiet, report_html=False, command=cells())
    damaged = tmp_path / "cells" / SUPERVISED.format(1)
    _damage(damaged, name)
    lines: list[str] = []
    result = run_grid(parse_grid(grid), tmp_path, log=lines.append, report_html=True, command=cells())
    assert sorted(o.status for o in result.outcomes) == ["failed", "skipped", "skipped", "skipped"]
    (failed,) = result.failed
    file = "model.safetensors" if name == "digest" else name
    assert failed.cell == damaged.name and str(damaged / file) in failed.message
    assert result.exit_status == 1
    assert {r["cell"] for r in read_csv(tmp_path / "results.csv")} == {c.name for c in parse_grid(grid).cells} - {
        damaged.name}
    assert "3 of 4 cells finished" in (tmp_path / "tables.md").read_text()
    assert damaged.name in (tmp_path / "report.html").read_text()
    grid_file = write_grid(tmp_path / "grid.yaml", grid)
    assert main(["ablate", str(grid_file), "--out", str(tmp_path), "--collect"]) == 0  # collecting goes on too
    capsys.readouterr()


def test_a_training_set_whose_data_cannot_be_read_fails_its_cells_only(cells, tmp_path):
    options = {**tiny_grid()["overrides"]["data.options"], "synthetic/hm3d": {"environments": 0}}
    grid = parse_grid(tiny_grid(train=["synthetic/replica", "synthetic/hm3d"], seeds=[0],
                                overrides={**tiny_grid()["overrides"], "data.options": options}))
    real = cells()

    def command(spec):  # the hm3d cells fail in their process, as its loader refuses the option there
        if "hm3d" in spec["folder"]:
            return [sys.executable, "-c", "import sys; print('ConfigError: Invalid environments: 0'); sys.exit(2)"]
        return real(spec)

    result = run_grid(grid, tmp_path, log=quiet, report_html=True, command=command)
    assert sorted(o.status for o in result.outcomes) == ["failed", "failed", "finished", "finished"]
    text = (tmp_path / "tables.md").read_text()
    assert "2 of 4 cells finished" in text and "Invalid environments: 0" in text


def test_a_data_options_typo_for_one_training_set_refuses_the_grid_before_anything_runs(tmp_path):
    options = {**tiny_grid()["overrides"]["data.options"], "synthetic/hm3d": {"environmentz": 3}}
    source = tiny_grid(train=["synthetic/replica", "synthetic/hm3d"], seeds=[0],
                       overrides={**tiny_grid()["overrides"], "data.options": options})
    with pytest.raises(GridError, match="synthetic/hm3d's loader takes no 'environmentz' .did you mean 'environments'"):
        parse_grid(source)


# ---- exit codes ----------------------------------------------------------------------------------
def test_failed_cells_and_an_unreadable_grid_exit_differently(cells, tmp_path, monkeypatch, capsys):
    from depth_recipes.ablate import runner

    grid = write_grid(tmp_path / "grid.yaml", tiny_grid(cells=[FAILING, {**FAILING, "seed": 8,
                                                                          "overrides": {"data.train_limit": 3}}]))
    monkeypatch.setattr(runner, "cell_command", cells(failing=("supervised",)))
    status = main(["ablate", str(grid), "--out", str(tmp_path / "out"), "--threads", "1"])
    assert status == runner.EXIT_CELLS_FAILED == 1
    (tmp_path / "bad.yaml").write_text("methods: [supervised\n")
    assert main(["ablate", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "out")]) == 2
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["ablate", "--help"])
    shown = " ".join(capsys.readouterr().out.split())  # argparse wraps the epilog
    assert "1 a cell failed or was flagged" in shown and "2 the grid cannot be read" in shown


# ---- one driver per folder ------------------------------------------------------------------------
def test_a_second_driver_on_the_same_out_is_refused(cells, tmp_path, monkeypatch, capsys):
    import fcntl

    from depth_recipes.ablate import runner

    out = tmp_path / "out"
    grid = write_grid(tmp_path / "grid.yaml", tiny_grid(seeds=[0]))
    monkeypatch.setattr(runner, "cell_command", cells())
    out.mkdir()
    with open(out / ".ablate.lock", "a+") as held:  # a first driver, training there
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write("pid 12345\n")
        held.flush()
        assert main(["ablate", str(grid), "--out", str(out), "--threads", "1"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "is in use by another ablate (pid 12345" in err and "--out" in err
        assert sorted(p.name for p in out.iterdir()) == [".ablate.lock"]  # nothing was started or written
        (out / "cells").mkdir()
        assert main(["ablate", str(grid), "--out", str(out), "--collect"]) == 2
        assert "is in use by another ablate" in capsys.readouterr().err
        fcntl.flock(held, fcntl.LOCK_UN)
    capsys.readouterr()
    assert main(["ablate", str(grid), "--out", str(out), "--threads", "1"]) == 0  # the lock is free again
    assert main(["ablate", str(grid), "--out", str(out), "--threads", "1"]) == 0  # and a finished driver left it
    assert not (out / ".ablate.lock").exists()  # removed as it is let go: an archived grid keeps none


# ---- the model axis: timm names and own models --------------------------------------------------
UNET = {"factory": "examples.own_model:build", "factory_args": {"width": 4, "levels": 2}}


def test_the_model_axis_takes_a_factory_labelled_by_it(cells, tmp_path):
    grid = parse_grid(tiny_grid(encoders=["test_resnet", {**UNET, "label": "unet"}], seeds=[0]))
    unet = [c for c in grid.cells if c.encoder == "unet"]
    assert [c.name for c in unet] == ["supervised__unet__synthetic-replica__seed0",
                                      "meta_init__unet__synthetic-replica__seed0"]
    assert unet[0].overrides["model.factory"] == UNET["factory"]
    assert unet[0].overrides["model.factory_args"] == UNET["factory_args"]
    timm_cell = next(c for c in grid.cells if c.encoder == "test_resnet")
    assert timm_cell.overrides["model.encoder"] == "test_resnet" and timm_cell.overrides.get("model.factory") is None
    result = run_grid(grid, tmp_path, log=quiet, report_html=False, command=cells())
    assert result.exit_status == 0
    assert {r["encoder"] for r in read_csv(tmp_path / "results.csv")} == {"test_resnet", "unet"}
    assert "| unet supervised | 1 |" in (tmp_path / "tables.md").read_text()
    (default,) = {c.encoder for c in parse_grid(tiny_grid(encoders=[UNET], seeds=[0])).cells}
    assert default == "examples.own_model:build"  # no label: the factory's path


@pytest.mark.parametrize("entry, message", [
    ({"factory": "examples.own_model:build", "width": 4}, "unknown key 'width' (an own model takes factory, "),
    ({"factory_args": {"width": 4}}, "an own model needs factory: 'package.module:function'"),
    ({"factory": "examples.own_model:build", "factory_args": [4]}, "factory_args must be a mapping"),
    (7, "7 is neither a timm encoder's name nor an own model"),
])
def test_a_bad_model_axis_entry_is_refused(entry, message):
    with pytest.raises(GridError, match=r"^grid: encoders\[1\]: ") as error:
        parse_grid(tiny_grid(encoders=["test_resnet", entry]))
    assert message in str(error.value)


def test_two_models_under_one_label_are_refused():
    with pytest.raises(GridError, match="encoders lists 'unet' twice"):
        parse_grid(tiny_grid(encoders=[{**UNET, "label": "unet"}, {**UNET, "factory_args": {"width": 8},
                                                                   "label": "unet"}]))
