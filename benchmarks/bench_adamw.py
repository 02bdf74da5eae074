"""The supervised stage's optimizer step: AdamW's for-loop, foreach and fused implementations.

One training step (forward, loss, backward, ``AdamW.step``) of the benchmark protocol's
DepthNet (``preset=bench``: ResNet-18, 48 × 48, batch 8) with each implementation, and the
optimizer step alone. ``SupervisedStage`` takes the fused kernel on CPU and CUDA
(``depth_recipes.training.stages.fused_if_supported``); this is the measurement behind that.

Variants run interleaved (A B C, then C B A), one thread, ``--steps`` steps per turn; we report
medians of thread CPU time over the rounds (the machine may be shared: its waiting is left out)
and each variant's median ratio to the for-loop within a round.

    .venv/bin/python benchmarks/bench_adamw.py [--rounds 8] [--steps 5]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from depth_recipes.losses import DepthLoss
from depth_recipes.recipes import create_recipe
from depth_recipes.training import build_model

VARIANTS = {"for-loop (torch's CPU default)": {"foreach": False}, "foreach": {"foreach": True},
            "fused": {"fused": True}}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = create_recipe("supervised", overrides=["preset=bench", "model.init_depth=2.0"]).config
    loss_fn = DepthLoss(config.loss.smoothness_weight)
    g = torch.Generator().manual_seed(0)
    image = torch.rand(8, 3, 48, 48, generator=g)
    depth = torch.rand(8, 1, 48, 48, generator=g) * 3 + 0.5
    valid = torch.ones(8, 1, 48, 48, dtype=torch.bool)
    setups = {}
    for name, kwargs in VARIANTS.items():
        model = build_model(config)
        setups[name] = (model, torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01, **kwargs))

    def train_step(model, optimizer):
        optimizer.zero_grad()
        loss_fn(model(image), depth, valid, image).backward()
        optimizer.step()

    for model, optimizer in setups.values():  # warm-up: the optimizer's state exists
        for _ in range(2):
            train_step(model, optimizer)
    step_times = {name: [] for name in setups}
    opt_times = {name: [] for name in setups}
    for r in range(args.rounds):
        for name in (list(setups) if r % 2 == 0 else list(reversed(setups))):
            model, optimizer = setups[name]
            start = time.thread_time()
            for _ in range(args.steps):
                train_step(model, optimizer)
            step_times[name].append((time.thread_time() - start) / args.steps)
            start = time.thread_time()
            for _ in range(args.steps):
                optimizer.step()
            opt_times[name].append((time.thread_time() - start) / args.steps)
    base = next(iter(setups))
    params = sum(p.numel() for p in setups[base][0].parameters())
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, torch {torch.__version__}, 1 thread; "
          f"DepthNet resnet18 48x48 batch 8, {params / 1e6:.1f} M parameters; "
          f"{args.rounds} rounds x {args.steps} steps")
    print("| AdamW | training step (ms) | × for-loop | optimizer step (ms) | × for-loop |")
    print("|---|---:|---:|---:|---:|")
    for name in setups:
        ratio = statistics.median(a / b for a, b in zip(step_times[name], step_times[base], strict=True))
        opt_ratio = statistics.median(a / b for a, b in zip(opt_times[name], opt_times[base], strict=True))
        print(f"| {name} | {1000 * statistics.median(step_times[name]):.1f} | {ratio:.3f} | "
              f"{1000 * statistics.median(opt_times[name]):.1f} | {opt_ratio:.3f} |")


if __name__ == "__main__":
    main()
