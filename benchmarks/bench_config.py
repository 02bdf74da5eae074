"""Resolving a recipe's config: one merge of all the overrides against one merge per key.

``build_config`` sets the dotted overrides in one OmegaConf merge (each merge copies the whole
config); the key-at-a-time merge (``config._merge_each``) is its reference and the path that
names a bad key. A grid driver resolves every cell's config, and the CLI one per command, so
this is start-up time users wait for. The two variants run interleaved (A B, then B A), each
resolving ``meta_init`` under the paper's and the bench preset with a grid cell's overrides; we
report medians of thread CPU time over the rounds and the ratio within each round.

    .venv/bin/python benchmarks/bench_config.py [--rounds 10] [--repeats 20]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

from depth_recipes.recipes import config, create_recipe

OVERRIDES = {"model.encoder": "resnet18", "data.train": "synthetic/replica", "data.size": [48, 48],
             "data.test": ["synthetic/va", "synthetic/nyu"], "meta.epochs": 1, "train.epochs": 5, "seed": 3}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=20, help="configs resolved per variant and round")
    args = parser.parse_args()
    variants = {"one merge (build_config)": config._merge, "a merge per key (reference)": config._merge_each}
    times: dict[str, list[float]] = {name: [] for name in variants}
    ratios = []
    for round_ in range(args.rounds):
        order = list(variants) if round_ % 2 == 0 else list(reversed(variants))
        for name in order:
            config._merge = variants[name]  # build_config looks the merge up at each call
            start = time.thread_time()
            for i in range(args.repeats):
                create_recipe("meta_init", overrides={**OVERRIDES, "preset": ("paper", "bench")[i % 2]})
            times[name].append((time.thread_time() - start) / args.repeats * 1000)
        config._merge = variants["one merge (build_config)"]
        one, each = (times[name][-1] for name in variants)
        ratios.append(one / each)
    print(f"{platform.processor() or platform.machine()}: resolving meta_init's config, ms of CPU (median of "
          f"{args.rounds} rounds × {args.repeats})")
    for name in variants:
        print(f"  {name:<30} {statistics.median(times[name]):6.1f} ms")
    print(f"  one merge / a merge per key: {statistics.median(ratios):.3f} "
          f"(rounds {min(ratios):.3f}–{max(ratios):.3f})")


if __name__ == "__main__":
    main()
