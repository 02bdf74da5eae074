"""BatchedReptile: vmap engine against the serial engine (issue 3), one CPU thread.

The sine task's 1-40-40-1 MLP, 10 shots per task, L = 5 inner SGD steps. Engines run
interleaved per K; medians of ``--repeats`` meta-iterations.

    .venv/bin/python benchmarks/bench_func.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from sine_tasks import mlp, sample_points, sample_tasks  # noqa: E402

from reptile_opt.func import BatchedReptile, sgd  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    print(f"machine: {platform.machine()}, torch {torch.__version__}, 1 thread; "
          f"1-40-40-1 MLP, 10 shots, L=5, {args.repeats} interleaved repeats")
    print(f"{'K':>5s} {'vmap ms':>10s} {'serial ms':>10s} {'speed-up':>9s}")
    for k in (8, 32, 128):
        batch = sample_points(*sample_tasks(k, g), 10, g)
        runs = {e: BatchedReptile(mlp(), torch.nn.functional.mse_loss, 5, sgd(0.02), 0.1, engine=e)
                for e in ("vmap", "serial")}
        times = {e: [] for e in runs}
        for br in runs.values():
            br.step(batch)
        for _ in range(args.repeats):
            for engine, br in runs.items():
                start = time.perf_counter()
                br.step(batch)
                times[engine].append(time.perf_counter() - start)
        v, s = statistics.median(times["vmap"]), statistics.median(times["serial"])
        print(f"{k:5d} {v * 1e3:10.2f} {s * 1e3:10.2f} {s / v:8.1f}x")


if __name__ == "__main__":
    main()
