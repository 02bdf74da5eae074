"""ReptileOptimizer against plain training on few-shot sine regression.

Both train the same 1-40-40-1 MLP with the same number of gradient steps on the same task
stream; each is then fine-tuned on 10 shots of unseen tasks and scored on 100 query points.
About 1.5 minutes on one thread of this project's (shared) CPU; `make demo` is the depth job, not this:

    .venv/bin/python examples/few_shot_regression.py [--iterations 3000] [--inner-steps 8] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from sine_tasks import adaptation_curve, mlp, sample_points, sample_tasks  # noqa: E402

from reptile_opt import FineGrainedTasks, ReptileOptimizer  # noqa: E402


def task_stream(iterations: int, shots: int, seed: int):
    """One batch per task: ``shots`` points of a freshly drawn sine."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(iterations):
        amplitude, phase = sample_tasks(1, g)
        x, y = sample_points(amplitude, phase, shots, g)
        yield x[0], y[0]


def train(model, opt, batches):
    for x, y in batches:
        opt.zero_grad()
        nn.functional.mse_loss(model(x), y).backward()
        opt.step()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--iterations", type=int, default=3000, help="meta-iterations (tasks)")
    parser.add_argument("--inner-steps", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    shots, L = 10, args.inner_steps

    results = {}
    for name in ("plain", "reptile"):
        model = mlp(args.seed)
        start = time.perf_counter()
        if name == "reptile":
            inner = torch.optim.SGD(model.parameters(), lr=0.02)
            opt = ReptileOptimizer(inner, inner_steps=L, meta_lr=0.1)
            batches = FineGrainedTasks(list(task_stream(args.iterations, shots, args.seed)), L)
        else:  # joint training: the same tasks, one step each, L times as many tasks
            opt = torch.optim.SGD(model.parameters(), lr=0.02)
            batches = task_stream(args.iterations * L, shots, args.seed)
        train(model, opt, batches)
        held_out = sample_tasks(100, torch.Generator().manual_seed(10_000 + args.seed))
        results[name] = adaptation_curve(model, held_out, shots=shots, lr=0.02, steps=[0, 1, 4, 8, 32],
                                         generator=torch.Generator().manual_seed(1))
        print(f"{name:8s} trained in {time.perf_counter() - start:5.1f}s")

    steps = list(results["plain"])
    print("\nquery MSE on 100 unseen tasks after k SGD steps on 10 shots (lower is better)")
    print("k        " + "".join(f"{k:>8d}" for k in steps))
    for name, curve in results.items():
        print(f"{name:8s} " + "".join(f"{curve[k]:8.3f}" for k in steps))


if __name__ == "__main__":
    main()
