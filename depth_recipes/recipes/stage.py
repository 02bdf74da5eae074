"""A recipe is a list of stages, as data; ``depth_recipes.training`` has one runner per kind."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["Stage", "STAGE_KINDS"]

# Per kind: (batches per update, optimizer steps per update), from the stage's settings. They
# are data: compute matching counts them before anything trains.
STAGE_KINDS: dict[str, tuple[Callable[[Any], int], Callable[[Any], int]]] = {
    # a ``train``/``pretrain`` section: an update is one (accumulated) optimizer step
    "supervised": (lambda s: s.accumulation_steps, lambda s: s.accumulation_steps),
    # the ``meta`` section: L inner steps on one batch ("same") or on L batches ("fresh")
    "reptile": (lambda s: s.inner_steps if s.mode == "fresh" else 1, lambda s: s.inner_steps),
    # the ``meta`` section: L support steps and the query step on one batch's halves
    "fomaml": (lambda s: 1, lambda s: s.inner_steps + 1),
}


@dataclass(frozen=True)
class Stage:
    """One stage of a recipe.

    ``kind`` is ``"reptile"`` or ``"fomaml"`` (settings: the ``meta`` section) or
    ``"supervised"`` (settings: a ``train``/``pretrain`` section); ``name`` is the ``stage``
    written into metrics.jsonl; ``evaluated``: the test sets are evaluated every
    ``eval_every`` epochs of this stage (the DSL stage of a recipe).
    """

    name: str
    kind: str
    epochs: int
    settings: Any
    evaluated: bool = False

    def __post_init__(self) -> None:
        if self.kind not in STAGE_KINDS:
            raise ValueError(f"Invalid stage kind: {self.kind!r} (valid: {', '.join(STAGE_KINDS)})")

    @property
    def batch_size(self) -> int:
        return self.settings.batch_size

    @property
    def batches_per_update(self) -> int:
        return STAGE_KINDS[self.kind][0](self.settings)

    @property
    def steps_per_update(self) -> int:
        """Optimizer steps (forward/backward passes) per update."""
        return STAGE_KINDS[self.kind][1](self.settings)
