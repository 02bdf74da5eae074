"""BatchedReptile engines against a per-task deep-copy loop, one CPU thread.

The sine task's 1-40-40-1 MLP, 10 shots per task, L = 5 inner SGD steps (lr 0.02), β = 0.1.
Per K the variants run interleaved; medians of ``--repeats`` meta-iterations, after a first step
(which for ``compile=True`` is the compilation, reported apart):

* deep-copy loop: per task, ``copy.deepcopy(model)`` and a new ``torch.optim.SGD``, L steps,
  θᴸ summed; then the meta SGD step on θ_meta − mean θᴸ (the learn2learn / pseudo-code way);
* ``BatchedReptile`` with ``engine="serial"``, ``engine="vmap"`` and ``compile=True``.

``--recompile`` then counts compilations when K and the shot count change, with torch.compile's
default (automatic dynamic shapes) and with ``dynamic=True``.

    .venv/bin/python benchmarks/bench_func.py [--repeats 15] [--ks 8,32,128] [--recompile]
"""

from __future__ import annotations

import argparse
import copy
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch._dynamo.utils import counters

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from sine_tasks import mlp, sample_points, sample_tasks  # noqa: E402

from reptile_opt.func import BatchedReptile, sgd  # noqa: E402

L, INNER_LR, META_LR, SHOTS = 5, 0.02, 0.1, 10
mse = torch.nn.functional.mse_loss


class DeepCopyLoop:
    """One deep copy of the model and one torch.optim.SGD per task."""

    def __init__(self, device: str | torch.device = "cpu"):
        self.model = mlp().to(device)
        self.meta_optimizer = torch.optim.SGD(self.model.parameters(), lr=META_LR)

    def step(self, batch):
        x, y = batch
        total = [torch.zeros_like(p) for p in self.model.parameters()]
        for k in range(x.shape[0]):
            learner = copy.deepcopy(self.model)
            inner = torch.optim.SGD(learner.parameters(), lr=INNER_LR)
            for _ in range(L):
                inner.zero_grad()
                mse(learner(x[k]), y[k]).backward()
                inner.step()
            for t, p in zip(total, learner.parameters(), strict=True):
                t += p.detach()
        for p, t in zip(self.model.parameters(), total, strict=True):
            p.grad = p.detach() - t / x.shape[0]
        self.meta_optimizer.step()


def batched(device: str | torch.device = "cpu", **kwargs):
    return BatchedReptile(mlp().to(device), mse, L, sgd(INNER_LR), META_LR, **kwargs)


def task_batch(k: int, generator: torch.Generator, shots: int = SHOTS, device: str | torch.device = "cpu"):
    """K sine tasks' [K, shots, 1] inputs and targets."""
    return tuple(t.to(device) for t in sample_points(*sample_tasks(k, generator), shots, generator))


def check_same_meta_step(reference, others) -> None:
    """After one step each, every engine's model equals the deep-copy loop's (to rounding)."""
    for other in others:
        for a, b in zip(reference.model.parameters(), other.model.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def speed(ks: list[int], repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    print(f"{'K':>5s} {'deep-copy ms':>13s} {'serial ms':>10s} {'vmap ms':>9s} {'compiled ms':>12s} "
          f"{'vmap ×':>7s} {'compiled ×':>11s} {'1st compiled step s':>20s}")
    for k in ks:
        batch = task_batch(k, g)
        runs = {"deep-copy": DeepCopyLoop(), "serial": batched(engine="serial"), "vmap": batched(),
                "compiled": batched(compile=True)}
        torch._dynamo.reset()
        first = {}
        for name, run in runs.items():
            start = time.perf_counter()
            run.step(batch)
            first[name] = time.perf_counter() - start
        check_same_meta_step(runs["deep-copy"], [runs[n] for n in ("serial", "vmap", "compiled")])
        times = {name: [] for name in runs}
        for _ in range(repeats):
            for name, run in runs.items():
                start = time.perf_counter()
                run.step(batch)
                times[name].append(time.perf_counter() - start)
        med = {name: statistics.median(ts) for name, ts in times.items()}
        print(f"{k:5d} {med['deep-copy'] * 1e3:13.2f} {med['serial'] * 1e3:10.2f} {med['vmap'] * 1e3:9.2f} "
              f"{med['compiled'] * 1e3:12.2f} {med['deep-copy'] / med['vmap']:6.1f}x "
              f"{med['deep-copy'] / med['compiled']:10.1f}x {first['compiled']:20.1f}")


def recompilation() -> None:
    g = torch.Generator().manual_seed(1)
    shapes = [(8, SHOTS), (32, SHOTS), (16, SHOTS), (64, SHOTS), (16, 20), (16, 5)]
    print("\nrecompilation: K, shots in this order:", shapes)
    for label, options in (("default (automatic dynamic)", True), ("dynamic=True", {"dynamic": True})):
        torch._dynamo.reset()
        counters.clear()
        run = batched(compile=options)
        cells = []
        for k, shots in shapes:
            before = counters["stats"]["unique_graphs"]
            batch = sample_points(*sample_tasks(k, g), shots, g)
            start = time.perf_counter()
            run.step(batch)
            compiled = counters["stats"]["unique_graphs"] - before
            cells.append(f"K={k},n={shots}: {'compile' if compiled else 'reuse'} {time.perf_counter() - start:.1f}s")
        print(f"  {label}: {counters['stats']['unique_graphs']} graphs; " + "; ".join(cells))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--ks", default="8,32,128", help="comma-separated task counts K")
    parser.add_argument("--recompile", action="store_true", help="also count recompilations")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"machine: {platform.machine()}, torch {torch.__version__}, 1 thread; 1-40-40-1 MLP, "
          f"{SHOTS} shots, L={L}, {args.repeats} interleaved repeats; × = deep-copy loop / engine")
    speed([int(k) for k in args.ks.split(",")], args.repeats)
    if args.recompile:
        recompilation()


if __name__ == "__main__":
    main()
