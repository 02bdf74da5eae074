"""``supervised``: direct supervised learning (DSL), the paper's baseline (§4 "Training Settings").

AdamW, lr 3e-4, weight decay 0.01, 15 epochs, 256 × 256, L2 loss; from random initialisation,
or from ImageNet weights through ``model.pretrained_path``.
"""

from __future__ import annotations

from .config import RecipeConfig
from .registry import register_recipe
from .stage import Stage


@register_recipe("supervised", "direct supervised learning (DSL): AdamW 3e-4, wd 0.01, 15 epochs, L2")
def supervised(config: RecipeConfig) -> list[Stage]:
    return [Stage("supervised", "supervised", config.train.epochs, config.train, evaluated=True)]
