"""The recipes under torchrun: 2 CPU processes (gloo), synced and local modes, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
import torch.distributed as dist
from safetensors.torch import load_file

from depth_recipes import cli
from depth_recipes.training import RunFolder

from .test_cli import TINY_ARGS

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
pytestmark = pytest.mark.xdist_group("torchrun")  # its module fixture is built once: one worker runs it


def torchrun(out, *args, wait=True):
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               "-m", "depth_recipes", "run", "meta_init", "--out", str(out), *TINY_ARGS, *args]
    if not wait:
        return subprocess.Popen(command, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
    return subprocess.run(command, env=ENV, capture_output=True, text=True, timeout=300)


def test_the_cli_leaves_a_callers_process_group_alone(tmp_path, capsys):
    # It destroys only the group it joined under torchrun: a script's own group is the script's.
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'init'}", rank=0, world_size=1)
    try:
        assert cli.main(["show", "meta_init"]) == 0
        assert dist.is_initialized()
    finally:
        dist.destroy_process_group()
    assert "meta_init" in capsys.readouterr().out


ARGS = ["meta.epochs=3", "checkpoint_every=2"]  # checkpoints inside the meta stage, for the kill below


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """The tiny meta_init run under torchrun in each distributed mode, trained once for this module."""
    out = tmp_path_factory.mktemp("torchrun")
    for mode in ("synced", "local"):
        done = torchrun(out / mode, f"distributed.mode={mode}", *ARGS)
        assert done.returncode == 0, done.stderr[-3000:]
    return out


@pytest.mark.slow
def test_meta_init_under_torchrun_in_both_modes(finished):
    for mode in ("synced", "local"):
        folder = RunFolder(finished / mode)
        assert folder.finished and "synthetic/va" in json.loads(folder.results.read_text())
        # 16 training images: 8 per rank, 2 batches of 4 each; rank 0 alone logs, once per update.
        assert [(r["stage"], r["step"]) for r in folder.read_metrics()] == [
            *(("meta", step) for step in range(2, 13, 2)), ("supervised", 1), ("supervised", 2)]
    again = torchrun(finished / "local", "distributed.mode=local", *ARGS)
    assert again.returncode == 0 and "is finished: nothing to train" in again.stdout
    # Local mode averages the explored weights once per meta-iteration instead of the gradients at
    # every inner step: with L = 2 steps of a nonlinear net the two trajectories differ.
    synced, local = (load_file(finished / mode / "model.safetensors") for mode in ("synced", "local"))
    assert not all(torch.equal(synced[k], local[k]) for k in synced)


@pytest.mark.slow
def test_torchrun_resume_after_sigkill_is_bit_identical(finished, tmp_path):
    args, reference = ARGS, finished / "synced"  # synced is the default mode
    killed = tmp_path / "killed"
    process = torchrun(killed, *args, wait=False)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            assert process.poll() is None, "the run ended before it could be killed"
            try:
                progress = torch.load(killed / "checkpoint.pt", weights_only=True)["progress"]
            except Exception:  # not written yet
                progress = None
            if progress and progress["stage"] == 0 and progress["epoch"] >= 1:
                break
            time.sleep(0.05)
        os.killpg(process.pid, signal.SIGKILL)  # the launcher and both ranks
    finally:
        process.wait()
    assert not RunFolder(killed).finished
    assert torchrun(killed, *args).returncode == 0
    a, b = load_file(reference / "model.safetensors"), load_file(killed / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert RunFolder(killed).read_metrics() == RunFolder(reference).read_metrics()
