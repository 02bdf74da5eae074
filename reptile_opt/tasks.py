"""FineGrainedTasks: turn any iterable of batches into Reptile's task stream.

Each batch (a minibatch of K samples, every one its own fine-grained task) is served for the
L inner steps of one meta-iteration:

* ``mode="same"`` serves each batch L times (the paper's eq. 1);
* ``mode="fresh"`` serves L consecutive batches, a new one per inner step (the authors' recipe;
  with K = 1 it is Lookahead).

``augment`` is applied anew at every inner step (the supplement's task augmentation).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator, Sized
from typing import Generic, TypeVar, cast

from ._checks import check_bool, check_choice, check_count
from .reptile import ReptileOptimizer

__all__ = ["FineGrainedTasks"]

Batch = TypeVar("Batch")
MODES = ("same", "fresh")


class FineGrainedTasks(Generic[Batch]):
    """An iterable over the batches of inner steps, ``inner_steps`` per meta-iteration.

    Args:
        iterable: any re-iterable source of batches (a ``DataLoader``, with a
            ``DistributedSampler`` too: ``set_epoch`` is passed through). A one-shot iterator
            (a generator) serves one pass; a later pass that gets no batch from it raises
            ``RuntimeError`` instead of being an empty epoch.
        inner_steps: L, an int, or the ``ReptileOptimizer`` the batches are for:
            ``FineGrainedTasks(loader, opt)`` takes L from ``opt.inner_steps`` (also after
            ``opt.load_state_dict`` changes it), so the meta steps cannot fall mid-batch.
        mode: ``"same"`` or ``"fresh"``.
        augment: ``batch -> batch``, called at every inner step.
        drop_last: in ``"fresh"`` mode, drop the batches at the end of an epoch that do not fill
            a whole meta-iteration (default), so every epoch ends on a meta step. With
            ``drop_last=False`` they are served, and the optimizer's step counter carries the
            unfinished meta-iteration into the next epoch. A bool.
        optimizer: the ``ReptileOptimizer`` to check an int ``inner_steps`` against: a
            mismatch is a ``ValueError`` here and at the start of every pass.

    In ``"fresh"`` mode batches are pulled from the source lazily, one per inner step (a
    ``DataLoader`` keeps prefetching as usual). To drop an incomplete last meta-iteration
    without looking ahead, ``drop_last=True`` uses ``len(iterable)`` and stops after the last
    whole one, never pulling the rest; a source without ``len()`` is instead read one
    meta-iteration (L batches) ahead, the only way to see that its last group is incomplete.
    """

    def __init__(
        self,
        iterable: Iterable[Batch],
        inner_steps: int | ReptileOptimizer,
        mode: str = "same",
        augment: Callable[[Batch], Batch] | None = None,
        *,
        drop_last: bool = True,
        optimizer: ReptileOptimizer | None = None,
    ) -> None:
        if optimizer is not None and not isinstance(optimizer, ReptileOptimizer):
            raise TypeError(f"Invalid optimizer: expected a ReptileOptimizer, got {type(optimizer).__name__}")
        steps: int | None
        if isinstance(inner_steps, ReptileOptimizer):
            if optimizer is not None and optimizer is not inner_steps:
                raise ValueError("Invalid optimizer: inner_steps is another ReptileOptimizer")
            optimizer, steps = inner_steps, None
        else:
            steps = check_count("inner_steps", inner_steps)
        check_choice("mode", mode, MODES)
        if augment is not None and not callable(augment):
            raise TypeError(f"Invalid augment: {augment!r} is not callable")
        check_bool("drop_last", drop_last)
        self.iterable = iterable
        self.optimizer = optimizer
        self._inner_steps = steps
        self.mode = mode
        self.augment = augment
        self.drop_last = drop_last
        self._passes = 0
        self._checked_inner_steps()

    @property
    def inner_steps(self) -> int:
        """L: the given int, else the optimizer's current ``inner_steps``."""
        return self._checked_inner_steps()

    def _checked_inner_steps(self) -> int:
        if self.optimizer is None:
            assert self._inner_steps is not None  # __init__ sets an int, an optimizer, or both
            return self._inner_steps
        if self._inner_steps is not None and self._inner_steps != self.optimizer.inner_steps:
            raise ValueError(
                f"Invalid inner_steps: {self._inner_steps}, but the ReptileOptimizer takes its meta "
                f"step every {self.optimizer.inner_steps} inner steps; pass the optimizer alone "
                "(FineGrainedTasks(loader, opt)) to take L from it"
            )
        return self.optimizer.inner_steps

    def __iter__(self) -> Iterator[Batch]:
        self._checked_inner_steps()  # a mismatch is refused before the pass starts
        one_shot = isinstance(self.iterable, Iterator)
        again = self._passes > 0
        self._passes += 1
        served = 0
        for batch in self._pass():
            served += 1
            yield batch
        if one_shot and again and served == 0:
            raise RuntimeError(
                f"FineGrainedTasks: the source ({type(self.iterable).__name__}) is a one-shot iterator "
                "that an earlier pass used up, so this pass has no batches; pass a re-iterable source "
                "(a list, a DataLoader) or a new FineGrainedTasks over a new iterator for each epoch"
            )

    def _pass(self) -> Iterator[Batch]:
        if self.mode == "same":
            for batch in self.iterable:
                for _ in range(self.inner_steps):
                    yield self._serve(batch)
            return
        if not self.drop_last:
            yield from map(self._serve, self.iterable)
            return
        try:
            whole = self._whole_batches(self._source_len())
        except TypeError:  # no len(): an incomplete last group shows only at its end
            yield from self._buffered_groups()
            return
        # One batch pulled per inner step; the remainder that cannot fill a meta-iteration is
        # never pulled.
        yield from map(self._serve, itertools.islice(self.iterable, whole))

    def _buffered_groups(self) -> Iterator[Batch]:
        pending: list[Batch] = []
        for batch in self.iterable:
            pending.append(batch)
            if len(pending) == self.inner_steps:
                yield from map(self._serve, pending)
                pending.clear()

    def _whole_batches(self, n: int) -> int:
        return n - n % self.inner_steps

    def _serve(self, batch: Batch) -> Batch:
        return batch if self.augment is None else self.augment(batch)

    def _source_len(self) -> int:
        """``len(self.iterable)``: a TypeError where the source has none (a generator, say)."""
        return len(cast(Sized, self.iterable))

    def __len__(self) -> int:
        n = self._source_len()
        if self.mode == "same":
            return n * self.inner_steps
        return self._whole_batches(n) if self.drop_last else n

    @property
    def meta_iterations(self) -> int:
        """Meta-iterations per pass (whole ones only)."""
        return len(self) // self.inner_steps

    def set_epoch(self, epoch: int) -> None:
        """Forward ``set_epoch`` to a DistributedSampler (or any source that has it)."""
        holders: tuple[object, ...] = (self.iterable, getattr(self.iterable, "sampler", None),
                                       getattr(self.iterable, "batch_sampler", None))
        for holder in holders:
            if hasattr(holder, "set_epoch"):
                holder.set_epoch(epoch)
                return

    def __repr__(self) -> str:
        steps = self._inner_steps
        if steps is None and self.optimizer is not None:
            steps = self.optimizer.inner_steps
        return f"FineGrainedTasks(inner_steps={steps}, mode={self.mode!r})"


