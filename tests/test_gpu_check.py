"""benchmarks/gpu_check.py runs everywhere: here, in --quick mode on CPU, its one table comes out
with every benchmark's CPU rows, and the CUDA rows are reported skipped (when there is no GPU)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
HEADER = "| benchmark | device | variant | median ms | ratio | target | met? |"


@pytest.mark.slow
def test_gpu_check_quick_on_cpu_prints_one_table_and_skips_cuda_rows():
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}  # CPU even on a GPU machine
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--quick"],
                          capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    lines = done.stdout.splitlines()
    tables = [i for i, line in enumerate(lines) if " ".join(line.split()) == HEADER]
    assert len(tables) == 1, done.stdout
    rows = []
    for line in lines[tables[0] + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    assert all(len(r) == 7 for r in rows)
    cpu = [r for r in rows if r[1] == "cpu"]
    for benchmark in ("overhead: 121-tensor MLP", "overhead: resnet18 DepthNet", "vmap:", "MAML", "recipes:"):
        measured = [r for r in cpu if r[0].startswith(benchmark)]
        assert measured and all(float(r[3]) > 0 for r in measured), benchmark
    assert {"ReptileOptimizer (default, bf16 autocast)", "vmap (eager)", "meta (same)"} <= {r[2] for r in cpu}
    cuda = [r for r in rows if r[1] == "cuda"]
    assert len(cuda) == 4 and all(r[3] == "skipped" and r[5].startswith("skipped") for r in cuda)
    assert "CUDA rows skipped: torch.cuda.is_available() is False" in done.stdout
    assert "ERROR" not in done.stdout


def test_gpu_check_rejects_unknown_benchmarks_and_devices(monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import gpu_check

    for argv, message in ((["--only", "overhead,nope"], "unknown benchmarks ['nope']"),
                          (["--devices", "tpu"], "--devices: cpu, cuda, cpu,cuda or auto, not 'tpu'")):
        with pytest.raises(SystemExit) as exit_:
            gpu_check.main(argv)
        assert exit_.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.slow
def test_gpu_check_quick_on_cuda_has_no_skipped_rows():
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--quick"],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "skipped: no CUDA device" not in done.stdout and "| cuda" in done.stdout
