"""Few-shot sine regression with the func layer: BatchedReptile, MAML, FOMAML and pretraining.

Each method meta-trains the 1-40-40-1 MLP from the same init on tasks drawn from the same
distribution (K = 8 tasks per meta-iteration, 10 shots); then every trained model is fine-tuned
with plain SGD (lr 0.01) on 10 shots of each of 100 held-out tasks, and scored on 100 query
points after 1, 2, 4, 8, 16, 32 steps. Repeated over seeds; prints mean ± std and writes a
markdown table and a plot.

    .venv/bin/python examples/sine_func_comparison.py --iterations 3000 --seeds 0 1 2 --out docs
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from sine_tasks import adaptation_curve, mlp, sample_points, sample_tasks  # noqa: E402

from reptile_opt.func import MAML, BatchedReptile, sgd  # noqa: E402

K, SHOTS, STEPS = 8, 10, [1, 2, 4, 8, 16, 32]
mse = nn.functional.mse_loss


def train(method: str, iterations: int, seed: int) -> nn.Module:
    model = mlp(seed)
    g = torch.Generator().manual_seed(seed)
    if method == "BatchedReptile":
        learner = BatchedReptile(model, mse, inner_steps=5, inner_optimizer=sgd(lr=0.02), meta_lr=0.5)
        for _ in range(iterations):
            learner.step(sample_points(*sample_tasks(K, g), SHOTS, g))
        return model
    outer = torch.optim.Adam(model.parameters(), lr=1e-3)
    maml = MAML(model, mse, inner_steps=1, inner_lr=0.01, first_order=(method == "FOMAML"))
    for _ in range(iterations):
        tasks = sample_tasks(K, g)
        support, query = sample_points(*tasks, SHOTS, g), sample_points(*tasks, SHOTS, g)
        outer.zero_grad()
        if method == "pretraining":  # joint training on all points, no adaptation
            mse(model(torch.cat([support[0], query[0]], 1)), torch.cat([support[1], query[1]], 1)).backward()
        else:
            maml.step(support, query)
        outer.step()
    return model


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=None, help="folder for sine_comparison.{md,png}")
    args = parser.parse_args()
    torch.set_num_threads(1)
    methods = ["BatchedReptile", "MAML", "FOMAML", "pretraining"]
    curves: dict[str, list[dict[int, float]]] = {m: [] for m in methods}
    for seed in args.seeds:
        held_out = sample_tasks(100, torch.Generator().manual_seed(10_000 + seed))
        for method in methods:
            start = time.perf_counter()
            model = train(method, args.iterations, seed)
            curves[method].append(adaptation_curve(model, held_out, shots=SHOTS, lr=0.01, steps=STEPS,
                                                   generator=torch.Generator().manual_seed(seed)))
            print(f"seed {seed} {method:15s} {time.perf_counter() - start:6.1f}s "
                  f"MSE@8 {curves[method][-1][8]:.3f}", flush=True)

    header = "| method | " + " | ".join(f"{s} step{'s' * (s > 1)}" for s in STEPS) + " |"
    lines = [header, "|---" * (len(STEPS) + 1) + "|"]
    for method, runs in curves.items():
        cells = []
        for s in STEPS:
            values = [r[s] for r in runs]
            spread = statistics.stdev(values) if len(values) > 1 else 0.0
            cells.append(f"{statistics.mean(values):.3f} ± {spread:.3f}")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "sine_comparison.md").write_text(table + "\n")  # pasted into docs/func.md
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for method, runs in curves.items():
            means = [statistics.mean(r[s] for r in runs) for s in STEPS]
            ax.plot(STEPS, means, marker="o", label=method)
        ax.set(xscale="log", xlabel="SGD adaptation steps on 10 shots", ylabel="query MSE (100 tasks)",
               title=f"Sine regression, {args.iterations} meta-iterations, seeds {args.seeds}")
        ax.set_xticks(STEPS, [str(s) for s in STEPS])
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out / "sine_comparison.png", dpi=100)


if __name__ == "__main__":
    main()
