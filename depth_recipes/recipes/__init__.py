"""The paper's recipes in a registry (timm style): ``create_recipe(name, **overrides)``.

=============  ==========================================================================
``supervised``  direct supervised learning (DSL), the paper's baseline
``meta_only``   single-stage Reptile meta-learning for as many epochs as DSL (Table 1)
``meta_init``   Algorithm 1: Reptile prior learning, then DSL from θ_prior (Tables 2–4)
``pretrain``    the supplement's simple pretraining stage, then DSL
``grad_accum``  the supplement's gradient accumulation baseline, settings 1 and 2
``maml``        first-order MAML prior learning, then DSL (Fig. 4)
=============  ==========================================================================

Each recipe is a short function from its resolved :class:`RecipeConfig` to a list of
:class:`Stage` (data); :class:`~depth_recipes.training.Trainer` runs them.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import ConfigError, RecipeConfig, build_config, config_to_yaml, parse_overrides
from .stage import Stage

__all__ = ["Recipe", "RecipeConfig", "Stage", "ConfigError", "register_recipe", "create_recipe", "list_recipes",
           "recipe_description", "compute_matched_overrides"]

StageBuilder = Callable[[RecipeConfig], list[Stage]]


@dataclass(frozen=True)
class _Entry:
    build: StageBuilder
    description: str
    defaults: dict[str, Any]


_REGISTRY: dict[str, _Entry] = {}


def register_recipe(name: str, description: str, defaults: Mapping[str, Any] | None = None
                    ) -> Callable[[StageBuilder], StageBuilder]:
    """Register ``build(config) -> [Stage, ...]`` as recipe ``name`` (``defaults``: dotted keys)."""

    def decorate(build: StageBuilder) -> StageBuilder:
        if name in _REGISTRY:
            raise ValueError(f"Recipe {name!r} is already registered")
        _REGISTRY[name] = _Entry(build, description, dict(defaults or {}))
        return build

    return decorate


def list_recipes() -> list[str]:
    return list(_REGISTRY)


def recipe_description(name: str) -> str:
    return _entry(name).description


def _entry(name: str) -> _Entry:
    if not isinstance(name, str):
        raise ConfigError(f"Invalid recipe name: {name!r} (expected one of: {', '.join(_REGISTRY)})")
    if name not in _REGISTRY:
        close = difflib.get_close_matches(name, _REGISTRY, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"Unknown recipe {name!r}{hint}; valid: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


class Recipe:
    """A resolved recipe: ``config``, its ``stages()``, and ``run(out)`` into a run folder."""

    def __init__(self, name: str, config: RecipeConfig) -> None:
        self.name, self.config = name, config

    def stages(self) -> list[Stage]:
        return _entry(self.name).build(self.config)

    def run(self, out: str | os.PathLike, *, progress: bool | None = None) -> dict[str, dict[str, float]]:
        """Train (resuming ``out`` if it holds this run unfinished) and evaluate; the test metrics.

        The one call from this layer into the layers below it (training, evaluation), made when
        a recipe is run: ``depth-recipes list``/``show`` and grid parsing never import them.
        """
        from ..train import Trainer

        return Trainer(self.config, self.stages(), out, progress=progress).fit()

    def to_yaml(self) -> str:
        return config_to_yaml(self.config)

    def __repr__(self) -> str:
        return f"Recipe({self.name!r}, stages={[s.name for s in self.stages()]})"


def create_recipe(name: str, *, config_file: str | Path | None = None,
                  overrides: Iterable[str] | Mapping[str, Any] = (), **dotted: Any) -> Recipe:
    """Recipe ``name`` with overrides: ``key=value`` strings, a mapping, or keywords.

    ``create_recipe("meta_init", preset="authors", **{"meta.epochs": 1})``; dotted keys as in
    ``depth-recipes show``. Order: defaults < recipe < preset < ``config_file`` < overrides.
    """
    entry = _entry(name)
    return Recipe(name, build_config(name, entry.defaults, {**parse_overrides(overrides), **dotted}, config_file))


def compute_matched_overrides(config: RecipeConfig, stages: list[Stage]) -> dict[str, Any]:
    """Overrides of ``supervised`` that match ``stages`` in gradient steps and images seen.

    A meta stage takes L inner steps per batch, so its epochs count L times; the supervised
    batch size is the meta batch size, so steps and images seen both match.
    """
    passes = sum(s.epochs * s.steps_per_update / s.batches_per_update for s in stages)
    sizes = {s.batch_size for s in stages}
    if len(sizes) != 1:
        raise ConfigError(f"Compute matching needs one batch size across stages, got {sorted(sizes)}")
    return {"train.epochs": round(passes), "train.batch_size": sizes.pop()}


# The recipe modules register themselves, in the paper's order.
from . import supervised, meta, baselines, maml  # noqa: E402,F401  # isort: skip
