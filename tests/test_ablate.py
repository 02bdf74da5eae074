"""The ablation runner: grid parsing, the cross product, the local and Ray backends, resuming
(finished cells skipped, a SIGKILLed driver's cell resumed from its checkpoint), failing cells,
and the outputs (results.csv, tables.md, report.html).

Scheduling, failures and resuming run on a stubbed cell command (a script that writes a finished
folder in a fraction of a second, or fails); one real grid (timm's 0.4M-parameter test_resnet at
32 × 32 on 16 images, a few seconds a cell, most of it the cell process's imports) runs end to end."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
import yaml

from depth_recipes.ablate import (
    METRIC_COLUMNS,
    RESULT_COLUMNS,
    GridError,
    load_grid,
    parse_grid,
    run_grid,
)
from depth_recipes.cli import main
from depth_recipes.recipes import compute_matched_overrides, create_recipe
from depth_recipes.recipes.config import config_to_yaml
from depth_recipes.training.runtime import machine_info

pytestmark = pytest.mark.xdist_group("ablate")  # its module fixture is built once: one worker runs it

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "data.size": [32, 32],
    "data.options": {"synthetic/replica": {"environments": 3, "views_per_environment": 8},  # 16 train images
                     "synthetic/va": {"views_per_environment": 1}},
    "data.test_limit": 4,
    "meta": {"epochs": 1, "batch_size": 4},
    "train": {"epochs": 1, "batch_size": 4},
}


def tiny_grid(**extra) -> dict:
    return {"name": "tiny", "methods": ["supervised", "meta_init"], "encoders": ["test_resnet"],
            "train": ["synthetic/replica"], "test": ["synthetic/replica", "synthetic/va"], "seeds": [0, 1],
            "overrides": TINY, **extra}


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def attempts(cell: Path) -> int:
    """How many times a cell process was started on the folder (one header line each)."""
    return (cell / "log.txt").read_text().count("\n==== ")


# ---- parsing ---------------------------------------------------------------------------------
def test_cross_product_names_order_and_overrides():
    grid = parse_grid(tiny_grid(methods=["supervised", {"id": "matched", "label": "DSL, matched", "match": "meta_init"},
                                         {"name": "meta_init", "overrides": {"meta.inner_steps": 2}}],
                                encoders=["resnet18", "convnext_atto"], seeds=[0, 1]))
    assert len(grid.cells) == 3 * 2 * 1 * 2
    assert len({c.name for c in grid.cells}) == len(grid.cells)
    assert grid.cells[0].name == "supervised__resnet18__synthetic-replica__seed0"
    assert [c.seed for c in grid.cells] == [0] * 6 + [1] * 6  # seeds outermost
    meta = next(c for c in grid.cells if c.method.id == "meta_init" and c.encoder == "convnext_atto")
    assert meta.overrides["model.encoder"] == "convnext_atto" and meta.overrides["meta.inner_steps"] == 2
    assert meta.overrides["data.test"] == ["synthetic/replica", "synthetic/va"]
    assert meta.overrides["data.size"] == [32, 32]
    reference = create_recipe("meta_init", overrides=meta.overrides)
    matched = next(c for c in grid.cells if c.method.id == "matched" and c.encoder == "convnext_atto")
    expected = compute_matched_overrides(reference.config, reference.stages())
    assert expected == {"train.epochs": 1 * 2 + 1, "train.batch_size": 4}
    assert {k: matched.overrides[k] for k in expected} == expected
    assert matched.method.recipe == "supervised" and matched.method.label == "DSL, matched"
    assert grid.comparisons == [("meta_init", "supervised"), ("meta_init", "matched")]


def test_variants_presets_and_explicit_cells():
    grid = parse_grid({
        "methods": [{"name": "pretrain",
                     "variants": {"a": {"pretrain.lr": 1e-3}, "b": {"label": "B", "pretrain.lr": 3e-4}}},
                    {"name": "meta_init", "preset": "authors"}],
        "test": ["synthetic/va"], "encoders": ["resnet18"], "train": ["synthetic/replica"], "seeds": [3],
        "overrides": TINY,
        "cells": [{"method": "pretrain-a", "seed": 9},
                  {"recipe": "supervised", "encoder": "convnext_atto", "overrides": {"train.lr": 1e-4}}],
        "compare": [{"treated": "meta_init-authors", "baselines": ["pretrain-a"]}],
    })
    names = [c.name for c in grid.cells]
    assert names == ["pretrain-a__resnet18__synthetic-replica__seed3", "pretrain-b__resnet18__synthetic-replica__seed3",
                     "meta_init-authors__resnet18__synthetic-replica__seed3",
                     "pretrain-a__resnet18__synthetic-replica__seed9",
                     "supervised__convnext_atto__synthetic-replica__seed3"]
    a, b, authors = grid.cells[:3]
    assert (a.method.label, b.method.label) == ("pretrain (a)", "B")
    assert a.overrides["pretrain.lr"] == 1e-3 and b.overrides["pretrain.lr"] == 3e-4
    assert create_recipe("meta_init", overrides=authors.overrides).config.meta.mode == "fresh"
    assert grid.cells[-1].overrides["train.lr"] == 1e-4
    assert grid.comparisons == [("meta_init-authors", "pretrain-a")]
    assert [m.id for m in grid.methods] == ["pretrain-a", "pretrain-b", "meta_init-authors", "supervised"]


def test_explicit_cells_alone():
    grid = parse_grid({"test": ["synthetic/va"], "overrides": TINY,
                       "cells": [{"recipe": "supervised", "encoder": "resnet18", "train": "synthetic/replica",
                                  "seed": 0}]})
    assert [c.name for c in grid.cells] == ["supervised__resnet18__synthetic-replica__seed0"]


def test_the_old_recipes_key_holds_the_methods_too():
    old = {**tiny_grid(), "recipes": ["supervised", "meta_init"]}
    del old["methods"]
    assert [c.name for c in parse_grid(old).cells] == [c.name for c in parse_grid(tiny_grid()).cells]
    with pytest.raises(GridError, match="both recipes: and methods:"):
        parse_grid({**tiny_grid(), "recipes": ["supervised"]})


@pytest.mark.parametrize("change, message", [
    ({"recipe": ["supervised"]}, "unknown key 'recipe' (did you mean 'methods'?)"),
    ({"methods": ["supervized"]}, "unknown recipe 'supervized'"),
    ({"methods": [{"nmae": "supervised"}]}, "methods[0]: unknown key 'nmae' (did you mean 'name'?)"),
    ({"methods": [{"name": "supervised", "overrides": [1]}]}, "methods[0]: "),
    ({"methods": [{"name": "supervised", "match": "nope"}]}, "matches 'nope', which is not a method id"),
    ({"methods": [{"name": "meta_init", "match": "supervised"}, "supervised"]}, "makes a compute-matched supervised"),
    ({"methods": ["supervised", "supervised"]}, "two methods have the id 'supervised'"),
    ({"methods": ["supervised", {"name": "meta_init", "label": "supervised"}]}, "two methods have the label"),
    ({"overrides": {"seed": 3}}, "overrides sets seed, which the grid's axes set"),
    ({"overrides": {"train.epoch": 3}}, "Unknown config key 'train.epoch'; did you mean train.epochs"),
    ({"seeds": [0, "one"]}, "seeds[1]: Value 'one' of type 'str' could not be converted to Integer"),
    ({"seeds": [True]}, "could not be converted to Integer"),
    ({"test": []}, "test is empty"),
    ({"encoders": None}, "the cross product needs encoders:, train: and seeds: (encoders missing)"),
    ({"train": ["synthetic/nope"]}, "Unknown dataset 'synthetic/nope'"),
    ({"cells": [{"method": "dsl", "seed": 0}]}, "unknown method 'dsl'"),
    ({"cells": [{"method": "supervised"}]}, "sets no seed: (the grid lists 2"),
    ({"compare": [{"treated": "maml"}]}, "'maml' is not a method id of the grid"),
    ({"compare": [{"treated": "meta_init", "baseline": ["supervised"]}]},
     "compare[0]: unknown key 'baseline' (did you mean 'baselines'?)"),
])
def test_grid_errors_name_the_problem(change, message):
    with pytest.raises(GridError, match="^grid") as error:
        parse_grid({**tiny_grid(), **change})
    assert message in str(error.value)


def test_example_grids_parse():
    grids = {path.stem: load_grid(path) for path in sorted((ROOT / "examples" / "grids").glob("*.yaml"))}
    assert set(grids) >= {"table1_meta_only", "tables23_meta_init", "supplement_baselines", "fig4_maml_vs_reptile"}
    for name, grid in grids.items():  # every table of +Meta against DSL has the compute-matched DSL beside it
        recipes = {m.recipe for m in grid.methods}
        if recipes & {"meta_only", "meta_init"} and "fig4" not in name and "precision" not in name:
            assert any(m.match for m in grid.methods), name
    baselines = {m.id for m in grids["supplement_baselines"].methods}
    assert {"grad_accum-s1_4", "grad_accum-s2_4", "grad_accum-s1_8", "grad_accum-s2_8"} <= baselines
    assert len([m for m in baselines if m.startswith("pretrain-")]) == 3


def test_bench_grids_that_copy_tables23_cells_have_their_configs():
    # bench_fig4 and bench_baselines reuse bench_tables23's ResNet-18 cells (docs/results.md): a copied
    # cell counts as finished only if the grid resolves it to the same config.
    tables23 = {cell.name: cell for cell in load_grid(ROOT / "examples" / "grids" / "bench_tables23.yaml").cells}
    for grid_name, shared in (("bench_fig4", 10), ("bench_baselines", 15)):
        cells = [cell for cell in load_grid(ROOT / "examples" / "grids" / f"{grid_name}.yaml").cells
                 if cell.name in tables23]
        assert len(cells) == shared, grid_name
        for cell in cells:
            assert config_to_yaml(cell.recipe().config) == config_to_yaml(tables23[cell.name].recipe().config)


def test_load_grid_file_errors(tmp_path):
    with pytest.raises(GridError, match="Grid file not found"):
        load_grid(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("methods: [supervised\n")
    with pytest.raises(GridError, match="Could not parse"):
        load_grid(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- supervised\n")
    with pytest.raises(GridError, match="must hold a mapping"):
        load_grid(tmp_path / "list.yaml")


# ---- running on a stubbed cell command -------------------------------------------------------------
FAILING = {"recipe": "supervised", "seed": 7, "overrides": {"data.train_limit": 2}}  # no full batch of 4

# A cell that trains nothing: it writes a finished run folder (the config the driver resolved, a
# results.json, a one-tensor weights file) in a fraction of a second, or fails as a seed-7 cell.
# Under STUB_SYNC (see `stub_sync`) the cells synchronise through a state file, so a test proves
# what ran at once instead of hoping two sleeps overlap:
# * "pair": each cell counts the cells running with it (the peak is recorded) and waits until
#   another cell has run alongside it, or every cell has started (the last one may run alone);
# * "hold": each cell writes <folder name>.pid and waits for a "release" file that the test
#   writes only once it is done (the driver must kill the cell before that).
# A cell that waits past STUB_WAIT_S says so in its log and fails: a hang guard, not a timing.
STUB = """
import fcntl, json, os, pathlib, struct, sys, time

spec, config_yaml = json.loads(sys.argv[1]), sys.argv[2]
folder = pathlib.Path(spec["folder"])
print("stub cell", folder.name, "GPU", os.environ.get("CUDA_VISIBLE_DEVICES"), flush=True)
sync = json.loads(os.environ.get("STUB_SYNC", "null"))


def shared(update):  # read-modify-write the state file under an exclusive lock
    with open(pathlib.Path(sync["dir"]) / "state.json", "r+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        state = json.loads(f.read())
        result = update(state)
        f.seek(0)
        f.truncate()
        f.write(json.dumps(state))
        return result


def arrive(state):
    state["running"].append(folder.name)
    state["started"] += 1
    state["peak"] = max(state["peak"], len(state["running"]))
    if len(state["running"]) > 1:  # every cell running now has run alongside another
        state["paired"] = sorted(set(state["paired"]) | set(state["running"]))


def wait(done, what):
    deadline = time.monotonic() + sync["wait_s"]
    while not done():
        if time.monotonic() > deadline:
            print(f"stub: {what} within {sync['wait_s']} s", flush=True)
            sys.exit(4)
        time.sleep(0.01)


if sync and sync["mode"] == "pair":
    shared(arrive)
    wait(lambda: shared(lambda s: folder.name in s["paired"] or s["started"] == sync["cells"]),
         "no other cell ran alongside")
elif sync and sync["mode"] == "hold":
    marker = pathlib.Path(sync["dir"]) / f"{folder.name}.pid"
    marker.with_suffix(".tmp").write_text(str(os.getpid()))
    marker.with_suffix(".tmp").replace(marker)  # whole, so the test never reads half a pid
    wait((pathlib.Path(sync["dir"]) / "release").exists, "the driver did not kill the cell")
    print("stub: released", flush=True)
    sys.exit(5)
try:
    if spec["overrides"]["seed"] == 7:
        print("ConfigError: Stage supervised: 2 training images make no full update", flush=True)
        sys.exit(3)
    (folder / "config.yaml").write_text(config_yaml)
    metrics = {"mae": 0.5, "abs_rel": 0.1 + spec["overrides"]["seed"] / 100, "rmse": 0.7, "delta1": 0.8,
               "delta2": 0.9, "delta3": 0.95, "protocol": "cross"}
    (folder / "results.json").write_text(json.dumps({t: metrics for t in spec["overrides"]["data.test"]}))
    header = json.dumps({"w": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}).encode()
    (folder / "model.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + bytes(4))
finally:
    if sync:  # the cell is done: it leaves the running count
        shared(lambda s: s["running"].remove(folder.name))
"""
STUB_WAIT_S = 120  # generous: shared CPUs start Python slowly


@pytest.fixture
def stub(tmp_path):
    """A cell command for run_grid(command=...): the stub script with the cell's resolved config."""
    script = tmp_path / "stub_cell.py"
    script.write_text(STUB)

    def command(spec):
        config = create_recipe(spec["recipe"], overrides=spec["overrides"]).config
        return [sys.executable, str(script), json.dumps(spec), config_to_yaml(config)]

    return command


@pytest.fixture
def stub_sync(tmp_path, monkeypatch):
    """``stub_sync(mode, cells=0)``: the stub cells synchronise in ``mode`` ("pair" or "hold", see
    STUB) over ``cells`` cells; the folder it returns holds state.json (and the hold mode's files)."""

    def start(mode: str, cells: int = 0) -> Path:
        folder = tmp_path / "stub_sync"
        folder.mkdir()
        (folder / "state.json").write_text(json.dumps({"running": [], "started": 0, "peak": 0, "paired": []}))
        monkeypatch.setenv("STUB_SYNC", json.dumps({"dir": str(folder), "mode": mode, "cells": cells,
                                                    "wait_s": STUB_WAIT_S}))
        return folder

    return start


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie, dead but not yet reaped, is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:  # gone meanwhile; or no /proc, where os.kill's answer stands
        return not Path("/proc/self").exists()


def test_local_backend_runs_workers_cells_at_once_and_reports_each(stub, stub_sync, tmp_path):
    grid = parse_grid(tiny_grid(seeds=[0, 1, 2], cells=[FAILING]))
    sync = stub_sync("pair", cells=len(grid.cells))
    lines: list[str] = []
    result = run_grid(grid, tmp_path, workers=2, threads=1, log=lines.append, report_html=False, command=stub)
    state = json.loads((sync / "state.json").read_text())
    assert state["started"] == 7 and state["running"] == []
    assert state["peak"] == 2  # two at a time, never three
    assert lines[0].endswith("7 cells, 0 finished, 7 to run on 2 local worker(s), 1 thread(s) each")
    assert sorted(line.split("]")[0] for line in lines[1:8]) == [f"[{i:>3}/7" for i in range(1, 8)]
    assert sorted(o.status for o in result.outcomes) == ["failed"] + ["finished"] * 6
    assert all(attempts(tmp_path / "cells" / c.name) == 1 for c in grid.cells)
    assert len(read_csv(tmp_path / "results.csv")) == 6 * 2


def test_a_failing_stub_cell_is_reported_with_its_last_log_line_then_rerun(stub, tmp_path):
    grid = parse_grid(tiny_grid(cells=[FAILING]))
    failed = "supervised__test_resnet__synthetic-replica__seed7"
    first = run_grid(grid, tmp_path, workers=2, threads=1, log=lambda _: None, report_html=False, command=stub)
    assert [o.cell for o in first.failed] == [failed] and first.exit_status == 1
    outcome = first.failed[0]
    assert outcome.message == "ConfigError: Stage supervised: 2 training images make no full update"
    assert outcome.log == str(tmp_path / "cells" / failed / "log.txt")
    assert json.loads((tmp_path / "status.json").read_text())[failed]["status"] == "failed"
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*/results.json")}
    again = run_grid(grid, tmp_path, workers=2, threads=1, log=lambda _: None, report_html=False, command=stub)
    assert sorted(o.status for o in again.outcomes) == ["failed"] + ["skipped"] * 4
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert attempts(tmp_path / "cells" / failed) == 2
    assert all(attempts(tmp_path / "cells" / c.name) == 1 for c in grid.cells if c.seed != 7)
    status = json.loads((tmp_path / "status.json").read_text())
    assert {s["status"] for name, s in status.items() if name != failed} == {"finished"}  # skips keep the record


def test_a_finished_cell_of_an_edited_grid_is_reported_not_reused(stub, tmp_path):
    run_grid(parse_grid(tiny_grid()), tmp_path, log=lambda _: None, report_html=False, command=stub)
    edited = tiny_grid(methods=[{"name": "supervised", "overrides": {"train.lr": 1e-4}}, "meta_init"])
    result = run_grid(parse_grid(edited), tmp_path, log=lambda _: None, report_html=False, command=stub)
    assert sorted(o.status for o in result.outcomes) == ["failed", "failed", "skipped", "skipped"]
    assert all("finished with another config" in o.message for o in result.failed)
    assert {r["recipe"] for r in read_csv(tmp_path / "results.csv")} == {"meta_init"}


def test_each_worker_slot_sees_its_own_gpu(stub, stub_sync, tmp_path, monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,5")
    grid = parse_grid(tiny_grid())
    sync = stub_sync("pair", cells=len(grid.cells))
    result = run_grid(grid, tmp_path, workers=2, threads=1, log=lambda _: None, report_html=False, command=stub)
    assert [o.status for o in result.outcomes] == ["finished"] * 4, [o.message for o in result.outcomes]
    assert json.loads((sync / "state.json").read_text())["peak"] == 2  # both slots busy at once
    seen = {(tmp_path / "cells" / c.name / "log.txt").read_text().split("stub cell ")[1].split()[2]
            for c in grid.cells}
    assert seen == {"3", "5"}


def test_an_interrupted_driver_takes_its_cells_down(stub, stub_sync, tmp_path):
    """Ctrl-C in the driver (SIGINT once both its cells have started and wait to be released, which
    the test does only at the end) kills both cell processes."""
    grid = parse_grid(tiny_grid(seeds=[0]))
    sync = stub_sync("hold")

    def pids() -> list[int]:
        return [int(p.read_text()) for p in sorted(sync.glob("*.pid"))]

    def interrupt_once_both_hold() -> None:
        deadline = time.monotonic() + STUB_WAIT_S  # a hang guard: the test fails below if they did not start
        while len(pids()) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGINT)

    # Python raises KeyboardInterrupt only under its own SIGINT handler, which it does not install when
    # started with SIGINT ignored (a background job of a shell without job control): install it here.
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    waiter = threading.Thread(target=interrupt_once_both_hold, daemon=True)
    waiter.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            run_grid(grid, tmp_path, workers=2, threads=1, log=lambda _: None, report_html=False, command=stub)
        waiter.join()
        held = pids()
        alive = [pid for pid in held if _alive(pid)]
    finally:
        (sync / "release").touch()  # whatever happened, no stub outlives the test
        waiter.join()
        signal.signal(signal.SIGINT, inherited)
    assert len(held) == 2, f"{len(held)} of the 2 cells started within {STUB_WAIT_S} s"  # both had started
    assert alive == []  # killed by the driver, not left waiting for the release
    for cell in grid.cells:
        log = (tmp_path / "cells" / cell.name / "log.txt").read_text()
        assert "stub cell" in log and "stub: " not in log  # neither was released nor gave up waiting
        assert not (tmp_path / "cells" / cell.name / "results.json").exists()


# ---- one real grid ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """2 recipes × 2 seeds and a cell that fails, on 2 local workers; then the same grid again."""
    out = tmp_path_factory.mktemp("ablation")
    grid = parse_grid(tiny_grid(cells=[FAILING]))
    lines: list[str] = []
    first = run_grid(grid, out, workers=2, threads=1, log=lines.append)
    stamps = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*/results.json")}
    again_lines: list[str] = []
    start = time.monotonic()
    again = run_grid(grid, out, workers=2, threads=1, log=again_lines.append, report_html=False)
    return out, grid, first, lines, stamps, again, again_lines, time.monotonic() - start


@pytest.mark.slow
def test_a_failing_cell_is_reported_and_the_rest_finish(ran):
    out, grid, first, lines, *_ = ran
    failed = "supervised__test_resnet__synthetic-replica__seed7"
    assert [o.cell for o in first.failed] == [failed] and first.exit_status == 1
    assert sorted(o.cell for o in first.outcomes if o.status == "finished") == sorted(
        c.name for c in grid.cells if c.name != failed)
    log = out / "cells" / failed / "log.txt"
    assert first.failed[0].log == str(log) and "make no full update" in first.failed[0].message
    assert any("FAILED" in line and str(log) in line for line in lines)
    assert "make no full update" in log.read_text()
    status = json.loads((out / "status.json").read_text())
    assert status[failed]["status"] == "failed"


@pytest.mark.slow
def test_rerun_skips_finished_cells(ran):
    out, grid, _, _, stamps, again, again_lines, _ = ran
    assert again_lines[0].endswith("5 cells, 4 finished, 1 to run on 2 local worker(s), 1 thread(s) each")
    assert sorted(o.status for o in again.outcomes) == ["failed"] + ["skipped"] * 4
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    for cell in grid.cells:
        if cell.seed != 7:
            assert attempts(out / "cells" / cell.name) == 1


@pytest.mark.slow
def test_results_csv(ran):
    out = ran[0]
    with open(out / "results.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames[:5]) == RESULT_COLUMNS
    assert tuple(reader.fieldnames[5:5 + len(METRIC_COLUMNS)]) == METRIC_COLUMNS
    assert len(rows) == 4 * 2  # finished cells × test sets
    assert {(r["recipe"], r["seed"]) for r in rows} == {(r, s) for r in ("supervised", "meta_init") for s in "01"}
    assert {r["test"]: r["protocol"] for r in rows} == {"synthetic/replica": "intra", "synthetic/va": "cross"}
    cell = out / "cells" / rows[0]["cell"]
    expected = json.loads((cell / "results.json").read_text())[rows[0]["test"]]
    assert float(rows[0]["abs_rel"]) == pytest.approx(expected["abs_rel"])
    assert all(0 <= float(r["delta1"]) <= 1 and float(r["mae"]) > 0 for r in rows)


@pytest.mark.slow
def test_tables_md(ran):
    text = (ran[0] / "tables.md").read_text()
    assert text.index("## Intra-dataset") < text.index("## Zero-shot cross-dataset")
    assert "### synthetic/replica → synthetic/replica (intra-dataset: no scaling)" in text
    assert "### synthetic/replica → synthetic/va (zero-shot cross-dataset: median scaling, 10 m cap)" in text
    assert "| method | n | MAE (m) ↓ | AbsRel ↓ | RMSE (m) ↓ | δ1 (%) ↑ | δ2 (%) ↑ | δ3 (%) ↑ |" in text
    assert "| comparison | pairs | ΔMAE (%) ↓ | ΔAbsRel (%) ↓ | ΔRMSE (%) ↓ | Δδ1 (pp) ↑ |" in text
    rows = [line for line in text.splitlines() if line.startswith("| supervised | 2 |")]
    assert len(rows) == 2 and all(line.count(" ± ") == 6 for line in rows)
    assert text.count("| meta_init vs supervised | 2 |") == 2  # paired over 2 seeds, in the Δ tables
    assert [n for n in range(1, 6) if f"**Table {n}.**" in text] == [1, 2, 3, 4]  # numbered: 2 per train → test
    assert text.count("| constant prediction (training median) |") == 2
    assert text.count("* meta_init vs supervised: AbsRel ") == 2 and "Learning gate (intra-dataset" in text
    assert "4 of 5 cells finished; seeds [0, 1, 7]" in text
    host = machine_info(torch.device("cpu"))
    assert f"Hosts (the cells' machine.jsonl): {host['cpu']}, {host['cores']} cores: 4 cells." in text


@pytest.mark.slow
def test_report_html_is_self_contained(ran):
    text = (ran[0] / "report.html").read_text()
    assert text.count("src='data:image/png;base64,") >= 3  # the effects' forest plot, loss curves, depth panels
    assert "<h2>Effects</h2>" in text and "<th>ΔAbsRel (%) ↓</th>" in text
    assert "Training loss: test_resnet on synthetic/replica" in text
    assert "Depth on synthetic/va: test_resnet trained on synthetic/replica" in text
    assert "<th>AbsRel ↓</th>" in text and "Failed cells" in text and "seed7" in text
    assert "http://" not in text and "https://" not in text


@pytest.mark.slow
def test_cli_ablate_exit_status_and_collect(ran, tmp_path, capsys):
    out = tmp_path / "copy"  # the shared folder stays as the other tests read it
    shutil.copytree(ran[0], out)
    grid_file = tmp_path / "grid.yaml"
    grid_file.write_text(yaml.safe_dump(tiny_grid(cells=[FAILING])))
    (out / "tables.md").unlink()
    machines = sorted(out.glob("cells/*/machine.jsonl"))
    machines[0].unlink()  # a cell trained before run folders recorded their hosts
    assert main(["ablate", str(grid_file), "--out", str(out), "--collect"]) == 0
    assert "cores: 3 cells; not recorded: 1 cell." in (out / "tables.md").read_text()
    for path in machines[1:]:
        path.unlink()
    assert main(["ablate", str(grid_file), "--out", str(out), "--collect"]) == 0
    assert "Hosts" not in (out / "tables.md").read_text()  # an archive from before: as it was written
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(tiny_grid(methods=["nope"])))
    assert main(["ablate", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "x")]) == 2
    assert "unknown recipe 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing ran


def _lock_free(folder: Path) -> bool:
    with open(folder / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        return True


@pytest.mark.slow
@pytest.mark.xdist_group("driver")  # a group of its own (it needs no module fixture): the other worker may take it
def test_sigkill_of_the_driver_loses_no_finished_work(tmp_path):
    """Kill -9 the driver while its second cell trains: the cell process dies with it, and the
    rerun skips the finished cell and resumes the other from its checkpoint."""
    grid = tiny_grid(seeds=[0], test=["synthetic/va"],
                     overrides={**TINY, "checkpoint_every": 4})
    grid_file = tmp_path / "grid.yaml"
    grid_file.write_text(yaml.safe_dump(grid))
    out = tmp_path / "out"
    command = [sys.executable, "-m", "depth_recipes", "ablate", str(grid_file), "--out", str(out), "--workers", "1",
               "--threads", "1"]  # not the default two threads beside the other test worker
    first, second = (out / "cells" / f"{r}__test_resnet__synthetic-replica__seed0" for r in ("supervised", "meta_init"))
    driver = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 900  # a guard against a hang, not a timing: shared CPUs are slow
    while not (second / "checkpoint.pt").is_file():
        assert driver.poll() is None and time.monotonic() < deadline, "the driver ended before the kill"
        time.sleep(0.05)
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    assert (first / "results.json").is_file() and not (second / "results.json").is_file()
    while not _lock_free(second):  # the cell process died with its driver
        assert time.monotonic() < deadline, "the cell process outlived its driver"
        time.sleep(0.05)
    lines: list[str] = []
    rerun = run_grid(load_grid(grid_file), out, workers=1, log=lines.append, report_html=False)
    assert rerun.exit_status == 0, lines
    assert "2 cells, 1 finished, 1 to run" in lines[0]
    assert (attempts(first), attempts(second)) == (1, 2)
    rows = [json.loads(line) for line in (second / "metrics.jsonl").read_text().splitlines()]
    steps = [(r["stage"], r["step"]) for r in rows]
    assert len(steps) == len(set(steps)) and [s for st, s in steps if st == "meta"] == [4, 8, 12, 16]
    assert len(read_csv(out / "results.csv")) == 2


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # a group of its own, as above
def test_ray_backend(tmp_path, monkeypatch):
    """The same tiny grid as Ray tasks on a local instance started by the driver."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    grid = parse_grid(tiny_grid(methods=["supervised", "meta_init"], seeds=[0], test=["synthetic/va"]))
    lines: list[str] = []
    result = run_grid(grid, tmp_path, backend="ray", threads=1, log=lines.append, report_html=False)
    assert result.exit_status == 0 and [o.status for o in result.outcomes] == ["finished"] * 2
    assert "on Ray (a local instance), 1 CPU(s) per cell" in lines[0]
    assert all(o.host for o in result.outcomes)
    assert len(read_csv(tmp_path / "results.csv")) == 2


def test_table_comparisons_are_paired_by_seed_and_holm_adjusted():
    from depth_recipes.ablate.tables import ablation_table

    base = {s: {"abs_rel": 0.40 + 0.05 * s, "rmse": 1.0 + 0.1 * s} for s in range(5)}
    # 2 % better on every seed, with a little noise: clear when paired, lost under the seeds' spread
    treated = {s: {"abs_rel": base[s]["abs_rel"] * (0.98 + 0.002 * (s % 2)), "rmse": base[s]["rmse"] + 0.1}
               for s in range(5)}
    metrics = (("abs_rel", "AbsRel", 1.0), ("rmse", "RMSE", 1.0))
    table, cells = ablation_table({"dsl": base, "meta": treated}, [("meta", "dsl")], metrics,
                                  constant={"abs_rel": 0.8, "rmse": 2.0})
    abs_rel, rmse = cells["meta vs dsl"]
    assert abs_rel.stats.n == 5 and abs_rel.stats.ci_high < 0 and abs_rel.significant
    assert abs_rel.p_holm == pytest.approx(abs_rel.stats.p_t)  # RMSE has no p-value: a family of one
    assert rmse.stats.p_t is None and "(no spread)" in str(rmse) and not rmse.significant  # every seed +0.1
    assert str(abs_rel).startswith("-1.") and str(abs_rel).endswith("*")
    assert table.rows[-1][0] == "constant prediction (training median)" and table.rows[-1][2] == "0.800"


@pytest.mark.parametrize(("seeds", "verdict"), [
    (1, "from 1 pair(s): no interval, so no conclusion."),
    (2, "from 2 pairs: too few for the interval to mean much, so no conclusion."),
    (3, "over 3 paired seeds; AbsRel is lower, and the difference survives Holm's adjustment"),
    (5, "over 5 paired seeds; AbsRel is lower, and the difference survives Holm's adjustment")])
def test_summaries_draw_no_conclusion_from_one_or_two_pairs(seeds, verdict):
    from depth_recipes.ablate.tables import ablation_table, summarize

    base = {s: {"abs_rel": 0.40 + 0.05 * s} for s in range(seeds)}
    treated = {s: {"abs_rel": base[s]["abs_rel"] * (0.9 + 0.01 * (s % 2))} for s in range(seeds)}
    metrics = (("abs_rel", "AbsRel", 1.0),)
    _, cells = ablation_table({"dsl": base, "meta": treated}, [("meta", "dsl")], metrics)
    assert verdict in summarize("meta vs dsl", cells["meta vs dsl"], metrics)


@pytest.mark.slow
def test_an_archived_grid_counts_as_finished_and_rebuilds_its_tables(ran, tmp_path):
    """The small files of finished cells (no weights) are enough: another machine rebuilds the
    tables from them and reruns nothing."""
    from depth_recipes.ablate.collect import ARCHIVED_FILES, ARCHIVED_IF_PRESENT

    out, grid = ran[0], ran[1]
    archive = tmp_path / "archive"
    for cell in grid.cells:
        source = out / "cells" / cell.name
        if (source / "model.safetensors").is_file():
            (archive / "cells" / cell.name).mkdir(parents=True)
            for name in ARCHIVED_FILES + ARCHIVED_IF_PRESENT:
                shutil.copy2(source / name, archive / "cells" / cell.name / name)

    def no_training(*args, **kwargs):
        raise AssertionError("an archived cell was run again")

    result = run_grid(parse_grid(tiny_grid()), archive, command=no_training, report_html=True)  # no failing cell
    assert [o.status for o in result.outcomes] == ["skipped"] * 4

    def tables(folder):
        return [line for line in (folder / "tables.md").read_text().splitlines()
                if line and "cells finished" not in line and not line.startswith("Not finished")]  # the failing cell

    assert tables(archive) == tables(out)
    assert "Training loss" in (archive / "report.html").read_text()  # curves from metrics.jsonl, no panels
