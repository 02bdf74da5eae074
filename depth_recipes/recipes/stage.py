"""A recipe is a list of stages, as data; ``depth_recipes.training`` has one runner per kind.

A stage kind's facts live here, once: the config section its settings come from and its step
counts, which compute matching reads before anything trains. Each runner in
``depth_recipes.training.stages`` declares the kind it trains.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .config import ConfigError, RecipeConfig

__all__ = ["Stage", "StageKind", "STAGE_KINDS", "compute_matched_overrides"]


@dataclass(frozen=True)
class StageKind:
    """A kind of stage: ``section`` is the config section its settings come from by default;
    per update it takes ``batches_per_update(s)`` batches and ``steps_per_update(s)``
    optimizer steps, from its settings ``s``."""

    name: str
    section: str
    batches_per_update: Callable[[Any], int]
    steps_per_update: Callable[[Any], int]


STAGE_KINDS: dict[str, StageKind] = {kind.name: kind for kind in (
    # an update is one (accumulated) optimizer step
    StageKind("supervised", "train", lambda s: s.accumulation_steps, lambda s: s.accumulation_steps),
    # L inner steps on one batch ("same") or on L batches ("fresh")
    StageKind("reptile", "meta", lambda s: s.inner_steps if s.mode == "fresh" else 1, lambda s: s.inner_steps),
    # L support steps and the query step on one batch's halves
    StageKind("fomaml", "meta", lambda s: 1, lambda s: s.inner_steps + 1),
)}
"""The stage kinds by name: `supervised`, `reptile` and `fomaml`."""


@dataclass(frozen=True)
class Stage:
    """One stage of a recipe.

    ``kind`` names a `StageKind` (``"supervised"``, ``"reptile"``, ``"fomaml"``); ``name`` is
    the ``stage`` written into metrics.jsonl; ``evaluated``: the test sets are evaluated every
    ``eval_every`` epochs of this stage (the DSL stage of a recipe); ``section``: the config
    section ``settings`` come from, which errors name (default: the kind's).
    """

    name: str
    kind: str
    epochs: int
    settings: Any
    evaluated: bool = False
    section: str = ""

    def __post_init__(self) -> None:
        if self.kind not in STAGE_KINDS:
            raise ValueError(f"Invalid stage kind: {self.kind!r} (valid: {', '.join(STAGE_KINDS)})")
        if not self.section:
            object.__setattr__(self, "section", STAGE_KINDS[self.kind].section)

    @property
    def batch_size(self) -> int:
        return self.settings.batch_size

    @property
    def batches_per_update(self) -> int:
        return STAGE_KINDS[self.kind].batches_per_update(self.settings)

    @property
    def steps_per_update(self) -> int:
        """Optimizer steps (forward/backward passes) per update."""
        return STAGE_KINDS[self.kind].steps_per_update(self.settings)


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
