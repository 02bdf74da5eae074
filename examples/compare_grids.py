"""One method of one grid against one method of another, paired by seed (docs/results.md).

A grid's own tables compare its methods with each other; this compares across grids, e.g. DSL
from the ImageNet stand-in against DSL from random initialisation (same seeds: same data order)::

    python examples/compare_grids.py docs/grids/bench_tables23_standin/results.csv:dsl \\
                                     docs/grids/bench_tables23/results.csv:dsl [metric]

Prints, per encoder and train → test set the two grids share, over the seeds both have: both
means ± std, the paired difference in % of the second (95 % paired-t interval), the seeds where
the first is worse, the paired t and Wilcoxon p-values (unadjusted), and the smallest difference
the paired t-test would detect with 80 % power at this spread and number of seeds (α = 0.05).
"""

from __future__ import annotations

import csv
import sys

from depth_recipes.ablate import compare_methods
from depth_recipes.reporting import format_values


def scores(spec: str, metric: str) -> dict[tuple[str, str, str], dict[int, float]]:
    """``results.csv:method`` as {(encoder, train set, test set): {seed: value}}."""
    path, method = spec.rsplit(":", 1)
    with open(path, newline="") as file:
        rows = [row for row in csv.DictReader(file) if row["method"] == method]
    if not rows:
        raise SystemExit(f"{path}: no rows of method {method!r}")
    by_key: dict[tuple[str, str, str], dict[int, float]] = {}
    for row in rows:
        seeds = by_key.setdefault((row["encoder"], row["train"], row["test"]), {})
        if int(row["seed"]) in seeds:  # two variants under one method name: pairing is ambiguous
            raise SystemExit(f"{path}: method {method!r} has two rows for {row['encoder']}, "
                             f"{row['train']} → {row['test']}, seed {row['seed']}")
        seeds[int(row["seed"])] = float(row[metric])
    return by_key


def main(argv: list[str]) -> None:
    if len(argv) not in (2, 3):
        raise SystemExit(__doc__)
    metric = argv[2] if len(argv) == 3 else "abs_rel"
    first, second = scores(argv[0], metric), scores(argv[1], metric)
    sign = -1 if metric.startswith("delta") else 1  # the δ accuracies: higher is better
    shared = [key for key in first if key in second]
    if not shared:
        raise SystemExit(f"{argv[0]} and {argv[1]} share no (encoder, train set, test set)")
    for key in shared:
        paired = [seed for seed in first[key] if seed in second[key]]
        a, b = ({seed: side[key][seed] for seed in paired} for side in (first, second))
        comparison = compare_methods(a, b, metric)  # as the grids' own Δ cells (no Holm here)
        c = comparison.stats
        worse = sum(sign * (a[seed] - b[seed]) > 0 for seed in paired)
        p_t = "–" if c.p_t is None else f"{c.p_t:.2f}"
        p_w = "–" if c.p_wilcoxon is None else f"{c.p_wilcoxon:.2f}"
        detectable = c.detectable()
        power = "–" if detectable is None else f"±{c.change(detectable):.1f}{c.unit}"
        print(f"{key[0]}, {key[1]} → {key[2]}: {format_values(list(a.values()), 1.0)} vs "
              f"{format_values(list(b.values()), 1.0)}; "
              f"{comparison}, worse {worse}/{c.n}, p_t {p_t}, p_w {p_w}, 80 % power at {power}")

if __name__ == "__main__":
    main(sys.argv[1:])
