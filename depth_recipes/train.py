"""The trainer's names where users have always imported them (``depth_recipes.train``).

The code lives in :mod:`depth_recipes.training` (runtime, data, run folder, stage runners, the
trainer); this module sits above it and the evaluation layer, and wires the two: its
:class:`Trainer` tests with :func:`depth_recipes.protocols.evaluate_all` unless told otherwise.
"""

from __future__ import annotations

import os

from .protocols import evaluate_all
from .recipes import Stage
from .recipes.config import RecipeConfig
from .training import (
    EpochOrder,
    RunFolder,
    build_model,
    collate,
    create_test_dataset,
    create_train_dataset,
    load_weights,
    median_depth,
    resolve_device,
    run_weights,
    seed_everything,
)
from .training import Trainer as _Trainer
from .training.trainer import Evaluate

__all__ = ["Stage", "Trainer", "RunFolder", "build_model", "load_weights", "run_weights", "create_train_dataset",
           "create_test_dataset", "median_depth", "resolve_device", "seed_everything", "EpochOrder", "collate"]


class Trainer(_Trainer):
    """``depth_recipes.training.Trainer`` testing with ``evaluate_all`` by default."""

    def __init__(self, config: RecipeConfig, stages: list[Stage], out: str | os.PathLike, *,
                 progress: bool | None = None, evaluate: Evaluate = evaluate_all) -> None:
        super().__init__(config, stages, out, evaluate=evaluate, progress=progress)
