"""The validation-split pilots that fixed ``preset=bench`` (docs/results.md, "Pilots").

Trains one recipe on 2,048 ``synthetic/hm3d`` images at 48 × 48 and scores it on the *val* split
of each test preset (new rooms, never the test sets), against the constant prediction::

    python examples/pilot_bench.py OUT supervised train.epochs=5
    python examples/pilot_bench.py OUT meta_only meta.epochs=1 meta.inner_lr=3e-3

``--bench`` pilots the protocol itself instead (``preset=bench`` on the val split: 256 rooms ×
8 views), e.g. another encoder or learning rate::

    python examples/pilot_bench.py --bench OUT supervised model.encoder=convnext_atto train.lr=3e-4

Prints the AbsRel of the run and of the constant, and their ratio, per test set. One thread,
as the grids' cells run.
"""

from __future__ import annotations

import json
import sys

import torch

from depth_recipes.gates import check_gates
from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import create_recipe

PILOT = ["model.encoder=resnet18", "data.train=synthetic/hm3d", "data.size=[48,48]", "data.train_limit=2048",
         "data.test=[synthetic/hm3d,synthetic/va,synthetic/nyu,synthetic/replica]", "data.test_split=val",
         "data.test_limit=240", "train.lr=1e-3", "train.schedule=cosine", "train.batch_size=8", "meta.batch_size=8",
         "device=cpu", "data.options={synthetic/va: {views_per_environment: 8}, "
         "synthetic/nyu: {views_per_environment: 4}, synthetic/replica: {views_per_environment: 60}}"]
BENCH_ON_VAL = ["preset=bench", "data.test_split=val", "device=cpu"]


def main(argv: list[str]) -> None:
    bench = argv[:1] == ["--bench"]
    argv = argv[1:] if bench else argv
    if len(argv) < 2:
        raise SystemExit(__doc__)
    out, recipe, overrides = argv[0], argv[1], argv[2:]
    torch.set_num_threads(1)
    run = create_recipe(recipe, overrides=(BENCH_ON_VAL if bench else PILOT) + overrides)
    results = run_recipe(run, out)
    for gate in check_gates(run.config, results):
        print(gate)
    print(json.dumps({g.test: round(g.ratio, 3) for g in check_gates(run.config, results)}))


if __name__ == "__main__":
    main(sys.argv[1:])
