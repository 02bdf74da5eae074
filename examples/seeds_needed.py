"""How many paired seeds a comparison needs before its 95 % interval answers (docs/protocol.md).

For a treated method against a baseline, per encoder and train → test set of a grid's results.csv,
on one metric (default AbsRel), in % of the baseline's mean::

    python examples/seeds_needed.py docs/grids/bench_tables23/results.csv meta_init dsl [metric]

Prints the mean paired difference m and its spread s over the seeds run, the paper's Δ where the
paper reports one (`depth_recipes.ablate.forest.PAPER_ABS_REL`), and two seed counts:

* ``n_plug``: the fewest pairs at which the paired-t 95 % interval, were m and s the truth, would
  exclude 0 or the paper's Δ (t quantile × s / √n below the larger of |m| and |m − Δ|);
* ``n_power``: the fewest pairs at which a paired t-test at α = 0.05 detects a true difference of
  that size (from 0, or from the paper's Δ, whichever is larger) with 80 % power
  (`PairedComparison.detectable`).

``n_plug`` is where the interval is expected to answer; ``n_power`` is where it answers four times
in five.
"""

from __future__ import annotations

import csv
import math
import sys
from dataclasses import replace

from depth_recipes.ablate.forest import PAPER_ABS_REL, paper_change
from depth_recipes.stats import paired_comparison

MAX_SEEDS = 200


def _scores(path: str, method: str, metric: str) -> dict[tuple[str, str, str], dict[int, float]]:
    out: dict[tuple[str, str, str], dict[int, float]] = {}
    with open(path, newline="") as file:
        for row in csv.DictReader(file):
            if row["method"] == method:
                out.setdefault((row["encoder"], row["train"], row["test"]), {})[int(row["seed"])] = float(row[metric])
    if not out:
        raise SystemExit(f"{path}: no rows of method {method!r}")
    return out


def seeds_needed(mean: float, spread: float, paper: float | None) -> tuple[int | None, int | None]:
    """(n_plug, n_power) for a mean paired difference ``mean`` with spread ``spread`` (same units as
    ``paper``, the paper's Δ, or None); None where no n up to `MAX_SEEDS` suffices."""
    from scipy import stats

    target = max(abs(mean), abs(mean - paper) if paper is not None else 0.0)
    if spread <= 0 or target <= 0:
        return None, None
    plug = next((n for n in range(2, MAX_SEEDS + 1)
                 if stats.t.ppf(0.975, n - 1) * spread / math.sqrt(n) < target), None)
    probe = paired_comparison([spread, -spread], [0.0, 0.0])  # any comparison: n and spread are replaced
    power = next((n for n in range(2, MAX_SEEDS + 1)
                  if (d := replace(probe, n=n, spread=spread, effect_size=1.0).detectable()) is not None
                  and d < target), None)
    return plug, power


def main(argv: list[str]) -> None:
    if len(argv) not in (3, 4):
        raise SystemExit(__doc__)
    path, treated, baseline = argv[:3]
    metric = argv[3] if len(argv) == 4 else "abs_rel"
    a, b = _scores(path, treated, metric), _scores(path, baseline, metric)
    papers = {key: paper_change(*values) for key, values in PAPER_ABS_REL["tables23"].items()} \
        if metric == "abs_rel" else {}
    print(f"{treated} vs {baseline}, {metric}, in % of the baseline's mean")
    for key in a:
        if key not in b:
            continue
        seeds = sorted(set(a[key]) & set(b[key]))
        base = sum(b[key][s] for s in seeds) / len(seeds)
        diffs = [100.0 * (a[key][s] - b[key][s]) / base for s in seeds]
        mean = sum(diffs) / len(diffs)
        spread = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (len(diffs) - 1)) if len(diffs) > 1 else 0.0
        paper = papers.get(key[1:])
        plug, power = seeds_needed(mean, spread, paper)
        shown = "–" if paper is None else f"{paper:+.1f}%"
        print(f"{key[0]}, {key[1]} → {key[2]}: n={len(seeds)}, m={mean:+.1f}%, s={spread:.1f}%, paper {shown}: "
              f"n_plug={plug or f'>{MAX_SEEDS}'}, n_power={power or f'>{MAX_SEEDS}'}")


if __name__ == "__main__":
    main(sys.argv[1:])
