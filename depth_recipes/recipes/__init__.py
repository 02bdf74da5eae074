"""The paper's recipes in a registry (timm style): ``create_recipe(name, **overrides)``.

| recipe | what it trains |
|---|---|
| `supervised` | direct supervised learning (DSL), the paper's baseline |
| `meta_only` | single-stage Reptile meta-learning for as many epochs as DSL (Table 1) |
| `meta_init` | Algorithm 1: Reptile prior learning, then DSL from θ_prior (Tables 2–4) |
| `pretrain` | the supplement's simple pretraining stage, then DSL |
| `grad_accum` | the supplement's gradient accumulation baseline, settings 1 and 2 |
| `maml` | first-order MAML prior learning, then DSL (Fig. 4) |

Each recipe is a short function from its resolved `RecipeConfig` to a list of
`Stage` (data); ``depth_recipes.pipeline.run_recipe`` trains and tests them.
"""

from __future__ import annotations

from .config import ConfigError, RecipeConfig
from .registry import Recipe, create_recipe, list_recipes, recipe_description, register_recipe
from .stage import Stage, compute_matched_overrides

__all__ = ["Recipe", "RecipeConfig", "Stage", "ConfigError", "register_recipe", "create_recipe", "list_recipes",
           "recipe_description", "compute_matched_overrides"]

# The recipe modules register themselves, in the paper's order.
from . import supervised, meta_learning, baselines, maml  # noqa: E402,F401  # isort: skip
