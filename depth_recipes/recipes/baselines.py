"""The supplement's baselines for meta-initialization's extra stage, then DSL.

* ``pretrain``: a simple supervised first stage of 5 epochs with AdamW at (lr, wd) =
  (1e-3, 0.1) by default; the supplement's other variants are (3e-4, 0.1) and (3e-4, 0.01)
  (``pretrain.lr=3e-4 pretrain.weight_decay=0.01``).
* ``grad_accum``: ``reptile_opt.GradientAccumulation`` over AdamW, accumulating
  ``grad_accum.steps`` = 4 batches at lr 1.2e-3 (3e-4 × steps; 8 steps: 2.4e-3). Setting 1
  accumulates in a 5-epoch first stage, then standard DSL; setting 2 accumulates inside DSL.
"""

from __future__ import annotations

from dataclasses import replace

from .config import RecipeConfig
from .registry import register_recipe
from .stage import Stage


@register_recipe("pretrain", "simple pretraining (5 epochs, AdamW (lr, wd) = (1e-3, 0.1)), then DSL")
def pretrain(config: RecipeConfig) -> list[Stage]:
    return [Stage("pretrain", "supervised", config.pretrain.epochs, config.pretrain, section="pretrain"),
            Stage("supervised", "supervised", config.train.epochs, config.train, evaluated=True)]


@register_recipe("grad_accum", "gradient accumulation (4 steps, lr 1.2e-3): setting 1 (first stage) or 2 (in DSL)")
def grad_accum(config: RecipeConfig) -> list[Stage]:
    accum = config.grad_accum
    accumulating = replace(config.train, lr=accum.lr, accumulation_steps=accum.steps)
    if accum.setting == 2:
        return [Stage("supervised", "supervised", config.train.epochs, accumulating, evaluated=True)]
    return [Stage("pretrain", "supervised", accum.epochs, replace(accumulating, epochs=accum.epochs)),
            Stage("supervised", "supervised", config.train.epochs, config.train, evaluated=True)]
