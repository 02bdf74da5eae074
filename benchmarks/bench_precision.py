"""The depth trainer's training step in fp32 and bf16 autocast, eager and ``torch.compile``d.

The bench network: a ResNet-18 DepthNet at 48 × 48, batch 8, the recipes' L2 loss and fused
AdamW, one thread. For each variant (fp32/bf16 × eager/compiled) we report the median step time
(``--steps`` timed steps per round, after ``--warmup``), its GFLOP/s (the step's FLOPs counted
once by ``torch.utils.flop_counter.FlopCounterMode`` on the eager fp32 step: the same arithmetic
in every variant) and that rate's share of the thread's matmul peak in the variant's dtype,
measured with a large square matmul (fp32, and bf16). Compiled variants report their first step
(compiling included) once. Variants run interleaved, A B C D then reversed, for ``--rounds``
rounds, and the per-round ratios to fp32 eager (neighbours in time) are given as medians: the
machine may be shared, so single numbers are noisy.

    .venv/bin/python benchmarks/bench_precision.py [--rounds 3] [--steps 10] [--size 48] [--no-compile]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from depth_recipes.losses import DepthLoss
from depth_recipes.models import DepthNet

BATCH = 8


def matmul_peak(dtype: torch.dtype, n: int = 1024, repeats: int = 5) -> float:
    """The thread's matmul rate in GFLOP/s: the best of ``repeats`` n × n products."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b  # oneDNN's first call sets up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


class Variant:
    """One network, optimizer and data in one precision, eager or compiled."""

    def __init__(self, dtype: torch.dtype | None, compiled: bool, size: int, seed: int = 0) -> None:
        torch.manual_seed(seed)
        self.name = f"{'bf16' if dtype else 'fp32'} {'compiled' if compiled else 'eager'}"
        self.dtype, self.compiled = dtype, compiled
        self.model = DepthNet("resnet18", init_depth=2.0)
        self.net = torch.compile(self.model) if compiled else self.model
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=1e-4, fused=True)
        self.loss = DepthLoss()
        g = torch.Generator().manual_seed(seed)
        self.image = torch.rand(BATCH, 3, size, size, generator=g)
        self.depth = 0.5 + 4 * torch.rand(BATCH, 1, size, size, generator=g)
        self.valid = torch.ones_like(self.depth, dtype=torch.bool)
        self.first_step_s: float | None = None

    def step(self) -> None:
        self.optimizer.zero_grad()
        with torch.autocast("cpu", dtype=self.dtype, enabled=self.dtype is not None):
            loss = self.loss(self.net(self.image), self.depth, self.valid, self.image)
        loss.backward()
        self.optimizer.step()

    def time_steps(self, steps: int, warmup: int) -> list[float]:
        if self.first_step_s is None:
            start = time.perf_counter()
            self.step()
            self.first_step_s = time.perf_counter() - start
        for _ in range(warmup):
            self.step()
        times = []
        for _ in range(steps):
            start = time.perf_counter()
            self.step()
            times.append(time.perf_counter() - start)
        return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per variant and round")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--size", type=int, default=48)
    parser.add_argument("--no-compile", dest="compile", action="store_false")
    args = parser.parse_args()
    torch.set_num_threads(1)

    peaks = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}
    variants = [Variant(None, False, args.size), Variant(torch.bfloat16, False, args.size)]
    if args.compile:
        variants += [Variant(None, True, args.size), Variant(torch.bfloat16, True, args.size)]
    counter = FlopCounterMode(display=False)
    with counter:
        variants[0].step()
    gflop = counter.get_total_flops() / 1e9

    times: dict[str, list[float]] = {v.name: [] for v in variants}
    ratios: dict[str, list[float]] = {v.name: [] for v in variants}
    for r in range(args.rounds):
        order = variants if r % 2 == 0 else variants[::-1]
        medians = {}
        for variant in order:
            step_times = variant.time_steps(args.steps, args.warmup)
            times[variant.name] += step_times
            medians[variant.name] = statistics.median(step_times)
        for name, median in medians.items():
            ratios[name].append(medians[variants[0].name] / median)
    peaks_after = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}

    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread, "
          f"ResNet-18 DepthNet {args.size}x{args.size}, batch {BATCH}, fused AdamW; "
          f"{args.rounds} rounds x {args.steps} steps, interleaved")
    print(f"training step: {gflop:.2f} GFLOP (FlopCounterMode); matmul peak (1024^3, before / after): "
          f"fp32 {peaks['fp32']:.1f} / {peaks_after['fp32']:.1f}, bf16 {peaks['bf16']:.1f} / "
          f"{peaks_after['bf16']:.1f} GFLOP/s")
    print("| step | ms (median) | GFLOP/s | share of the dtype's matmul peak | speed vs fp32 eager (median of rounds) "
          "| first step (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for variant in variants:
        ms = statistics.median(times[variant.name]) * 1e3
        rate = gflop / (ms / 1e3)
        peak = max(peaks["bf16" if variant.dtype else "fp32"], peaks_after["bf16" if variant.dtype else "fp32"])
        first = f"{variant.first_step_s:.1f}" if variant.compiled else ""
        print(f"| {variant.name} | {ms:.0f} | {rate:.1f} | {100 * rate / peak:.0f} % | "
              f"{statistics.median(ratios[variant.name]):.2f}x | {first} |")


if __name__ == "__main__":
    main()
