"""Render speed of the synthetic RGB-D presets at 128 × 128 on one core (target ≥ 200/s).

Presets run interleaved, ``--repeats`` rounds of ``--images`` renders each (no cache); we report
the median rate per preset.

    .venv/bin/python benchmarks/bench_synthetic.py [--repeats 7] [--images 40]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from depth_recipes.data.synthetic import PRESETS, SyntheticDataset


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--size", type=int, default=128)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sets = {p: SyntheticDataset(p, "test", size=(args.size, args.size)) for p in PRESETS}
    rates: dict[str, list[float]] = {p: [] for p in PRESETS}
    for r in range(args.repeats + 1):
        for preset, ds in sets.items():
            start = time.perf_counter()
            for i in range(args.images):
                ds[(r * args.images + i) * 7 % len(ds)]
            if r:  # round 0 warms up
                rates[preset].append(args.images / (time.perf_counter() - start))
    print(f"machine: {platform.machine()}, torch {torch.__version__}, 1 thread, {args.size}×{args.size}, "
          f"{args.repeats} interleaved rounds of {args.images} images")
    for preset, values in rates.items():
        print(f"{preset:10s} {statistics.median(values):7.0f} images/s  (min {min(values):.0f}, max {max(values):.0f})")


if __name__ == "__main__":
    main()
