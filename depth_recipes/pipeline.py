"""A recipe trained into a run folder and tested: the recipes, training and evaluation wired.

The recipes layer is data and the trainer takes its ``evaluate`` function as an argument, so
neither imports the layer above it; this module, above both, joins them.
"""

from __future__ import annotations

import os

from .protocols import evaluate_all
from .recipes import Recipe
from .training import Trainer

__all__ = ["run_recipe"]


def run_recipe(recipe: Recipe, out: str | os.PathLike, *, progress: bool | None = None) -> dict[str, dict[str, float]]:
    """Train ``recipe`` into the run folder ``out`` (resuming it if it holds this run unfinished)
    and test it on ``data.test``; the test metrics, as written to ``results.json``.

    ``progress``: tqdm bars (``None``: when stderr is a terminal). On a finished folder it
    trains nothing and reads the results back.
    """
    return Trainer(recipe.config, recipe.stages(), out, evaluate=evaluate_all, progress=progress).fit()
