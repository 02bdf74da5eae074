"""The recipe registry (timm's ``_registry.py``): ``register_recipe``, ``create_recipe``, ``list_recipes``.

A recipe is registered by name with a short description and its default overrides; a
`Recipe` is data (a resolved config and its stages). Nothing here trains:
``depth_recipes.pipeline.run_recipe`` does, from the layer above training and evaluation.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import ConfigError, RecipeConfig, build_config, config_to_yaml, parse_overrides
from .stage import Stage

__all__ = ["Recipe", "register_recipe", "create_recipe", "list_recipes", "recipe_description"]

StageBuilder = Callable[[RecipeConfig], list[Stage]]


@dataclass(frozen=True)
class _Entry:
    build: StageBuilder
    description: str
    defaults: dict[str, Any]
    unused: tuple[str, ...] = ()  # keys the recipe does not apply: refused at other than their defaults


_REGISTRY: dict[str, _Entry] = {}


def register_recipe(name: str, description: str, defaults: Mapping[str, Any] | None = None, *,
                    unused: Iterable[str] = ()) -> Callable[[StageBuilder], StageBuilder]:
    """Register ``build(config) -> [Stage, ...]`` as recipe ``name`` (``defaults``: dotted keys;
    ``unused``: dotted keys its stages do not apply, refused at any value but the schema's default)."""

    def decorate(build: StageBuilder) -> StageBuilder:
        if name in _REGISTRY:
            raise ValueError(f"Recipe {name!r} is already registered")
        _REGISTRY[name] = _Entry(build, description, dict(defaults or {}), tuple(unused))
        return build

    return decorate


def list_recipes() -> list[str]:
    """The registered recipe names, in registration order."""
    return list(_REGISTRY)


def recipe_description(name: str) -> str:
    """The one-line description `name` was registered with (`depth-recipes list` prints it)."""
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
    """A resolved recipe, as data: ``config`` and its ``stages()``.

    ``depth_recipes.pipeline.run_recipe(recipe, out)`` trains and tests it into a run folder."""

    def __init__(self, name: str, config: RecipeConfig) -> None:
        self.name, self.config = name, config

    def stages(self) -> list[Stage]:
        return _entry(self.name).build(self.config)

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
    given = {**parse_overrides(overrides), **dotted}
    config = build_config(name, entry.defaults, given, config_file)
    _refuse_unused(name, entry.unused, config, given, config_file)
    entry.build(config)  # the stages: a recipe's own refusals (maml's batch halves) at show as at run
    return Recipe(name, config)


def _refuse_unused(name: str, unused: tuple[str, ...], config: RecipeConfig, given: Mapping[str, Any],
                   config_file: str | Path | None) -> None:
    """A key recipe ``name`` does not apply, set to other than its default (config.yaml would record
    it as applied): refused, naming where it came from."""
    if not unused:
        return
    from dataclasses import asdict

    from .config import flatten_overrides, load_yaml_overrides

    values, defaults = flatten_overrides(asdict(config)), flatten_overrides(asdict(RecipeConfig()))
    for key in unused:
        if values[key] == defaults[key]:
            continue
        from_file = config_file is not None and key in load_yaml_overrides(config_file)
        source = "" if key in given else f", set by {config_file}" if from_file else f", set by preset={config.preset}"
        raise ConfigError(f"Invalid {key}={values[key]!r}{source}: recipe {name} does not apply it; leave it at "
                          f"{defaults[key]!r}")
