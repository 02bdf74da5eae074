"""``meta_only`` and ``meta_init``: Reptile over fine-grained tasks (§3, eq. 1–2, Algorithm 1).

Per meta-iteration a batch of K = 50 RGB-D pairs, each its own task, is explored by L = 4
plain-SGD steps (α = 1e-3 for ResNets, 5e-4 for ConvNeXts) on the same batch, and the meta
weights move β = 0.5 of the way toward the explored ones: ``ReptileOptimizer`` over
``FineGrainedTasks``. ``meta_init`` then runs DSL from θ_prior (Algorithm 1: N = 5 meta
epochs, then 15 supervised); ``meta_only`` meta-learns for as many epochs as DSL (Table 1).
"""

from __future__ import annotations

from .config import RecipeConfig
from .registry import register_recipe
from .stage import Stage


@register_recipe("meta_only", "single-stage Reptile meta-learning for as many epochs as DSL (Table 1)",
                 {"meta.epochs": 15})
def meta_only(config: RecipeConfig) -> list[Stage]:
    return [Stage("meta", "reptile", config.meta.epochs, config.meta)]


@register_recipe("meta_init", "Algorithm 1: Reptile prior learning (5 epochs, L=4, K=50), then DSL")
def meta_init(config: RecipeConfig) -> list[Stage]:
    return [Stage("meta", "reptile", config.meta.epochs, config.meta),
            Stage("supervised", "supervised", config.train.epochs, config.train, evaluated=True)]
