"""The learning gates: a run is compared with methods only once it clearly beats a constant.

A network that predicts one depth everywhere scores far from zero error (AbsRel ≈ 0.8 intra-
dataset on the synthetic HM3D stand-in, ≈ 0.4 zero-shot once median scaling has removed its
scale), and a comparison between two runs near that level compares constants. So every table of
the benchmark states, for its baseline, the ratio of its AbsRel to the constant prediction's on
the same test images, against these gates:

* zero-shot (median-scaled) test sets: ≤ 0.85 × the constant's AbsRel;
* intra-dataset test sets: ≤ 0.6 × the constant's.

The constant is the training set's median depth (`depth_recipes.training.median_depth`, the
value the decoder starts at); under median scaling any constant scores the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .metrics import DepthEvaluator
from .protocols import protocol_for
from .recipes.config import RecipeConfig
from .training import create_test_dataset, create_train_dataset, median_depth

__all__ = ["GATES", "Gate", "constant_scores", "check_gates"]

GATES = {"cross": 0.85, "intra": 0.6}
"""The largest ratio of a baseline's AbsRel to the constant prediction's, by protocol (`cross`: zero-
shot, median-scaled; `intra`: intra-dataset)."""


@dataclass(frozen=True)
class Gate:
    """A baseline's learning gate on one test set: its AbsRel against the constant prediction's on the same
    images; `ratio` is their quotient, `limit` the protocol's gate (`GATES`), and `passed` whether the
    ratio is within it.
    """
    test: str
    protocol: str  # "intra" or "cross"
    abs_rel: float
    constant: float  # the constant prediction's AbsRel on the same images

    @property
    def ratio(self) -> float:
        return self.abs_rel / self.constant

    @property
    def limit(self) -> float:
        return GATES[self.protocol]

    @property
    def passed(self) -> bool:
        return self.ratio <= self.limit

    def __str__(self) -> str:
        verdict = "passes" if self.passed else "FAILS"
        return (f"{self.test} ({self.protocol}): AbsRel {self.abs_rel:.3f} = {self.ratio:.2f} × the constant's "
                f"{self.constant:.3f}; gate ≤ {self.limit:.2f}: {verdict}")


@torch.no_grad()
def constant_scores(config: RecipeConfig, depth: float | None = None) -> dict[str, dict[str, float]]:
    """The metrics of predicting ``depth`` (default: the training median) on every test set."""
    depth = median_depth(create_train_dataset(config)) if depth is None else depth
    scores = {}
    for test in config.data.test:
        protocol = protocol_for(config.data.train, test)
        evaluator = DepthEvaluator(cap=protocol.cap, median_scale=protocol.median_scale, crop=protocol.crop,
                                   min_valid_depth=protocol.min_valid_depth)
        dataset = create_test_dataset(config, test)
        for i in range(len(dataset)):
            item = dataset[i]
            evaluator.update(torch.full_like(item["depth"][None], depth), item["depth"][None],
                             valid=item["valid"][None])
        scores[test] = evaluator.compute()
    return scores


def check_gates(config: RecipeConfig, results: dict[str, dict[str, float]],
                constants: dict[str, dict[str, float]] | None = None) -> list[Gate]:
    """One `Gate` per test set of ``results`` (a run's results.json)."""
    constants = constant_scores(config) if constants is None else constants
    return [Gate(test, protocol_for(config.data.train, test).name, results[test]["abs_rel"],
                 constants[test]["abs_rel"]) for test in results]
