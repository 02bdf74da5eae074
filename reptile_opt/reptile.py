"""ReptileOptimizer: Reptile meta-learning as a wrapper around any torch.optim optimizer.

Per meta-iteration, starting from the slow weights θ_meta, the wrapped (inner) optimizer takes
L steps to θᴸ; then the meta optimizer takes one step on the slow weights with the
pseudo-gradient θ_meta − θᴸ, and the model is put on the new slow weights. With the default
meta optimizer, SGD(lr=β), that step is the interpolation

.. math::
    \\theta_{meta} \\leftarrow \\theta_{meta} + \\beta\\,(\\theta^L - \\theta_{meta}).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

import torch
from torch import Tensor
from torch.optim import SGD, Optimizer

from ._checks import check_count, check_rate
from ._wrapper import WrappedOptimizer, check_inner
from .errors import NonFiniteError
from .functional import _multi_tensor_reptile_update, _single_tensor_reptile_update, all_finite

__all__ = ["ReptileOptimizer", "apply_meta_step", "is_plain_sgd"]

MetaOptimizerFactory = Callable[[list[dict[str, Any]]], Optimizer]


class ReptileOptimizer(WrappedOptimizer):
    """Reptile (Nichol et al. 2018) over any inner optimizer; Lookahead is a special case.

    Args:
        inner: the optimizer of the inner loop (any ``torch.optim.Optimizer``). Its
            ``param_groups`` are shared, so schedulers on this optimizer schedule α.
        inner_steps: L, the inner steps per meta-iteration (an int ≥ 1).
        meta_lr: β ≥ 0, the lr of the default meta optimizer ``SGD(lr=meta_lr)``.
        meta_optimizer: a factory ``params -> Optimizer`` for the meta step, called with one
            param group of slow weights per inner param group, e.g.
            ``functools.partial(torch.optim.Adam, lr=1e-3)``. Default: ``SGD(lr=meta_lr)``.
        reset_inner_state: clear the inner optimizer's state (momenta, Adam moments) after
            every meta step, so each meta-iteration starts the inner optimizer afresh.
        foreach: use multi-tensor kernels in the meta step (default: True).

    Call ``step()`` once per inner step; every ``inner_steps``-th call also does the meta step.
    Buffers (BatchNorm running statistics) are not meta-learned: they follow the inner
    trajectory. Parameters with ``requires_grad=False`` sit out the meta step: they are neither
    interpolated nor reset, and their slow copy follows them.
    """

    def __init__(
        self,
        inner: Optimizer,
        inner_steps: int,
        meta_lr: float = 1.0,
        *,
        meta_optimizer: MetaOptimizerFactory | None = None,
        reset_inner_state: bool = False,
        foreach: bool | None = None,
    ) -> None:
        check_inner(inner)
        check_count("inner_steps", inner_steps)
        check_rate("meta_lr", meta_lr)
        if meta_optimizer is not None and not callable(meta_optimizer):
            raise TypeError(f"Invalid meta_optimizer: {meta_optimizer!r} is not callable")

        slow_groups = [_slow_copy(group["params"]) for group in inner.param_groups]
        meta_param_groups = [{"params": slow} for slow in slow_groups]
        if meta_optimizer is None:
            meta = SGD(meta_param_groups, lr=meta_lr)
        else:
            meta = meta_optimizer(meta_param_groups)
            if not isinstance(meta, Optimizer):
                raise TypeError(
                    f"Invalid meta_optimizer: the factory returned {type(meta).__name__}, "
                    "not a torch.optim.Optimizer"
                )

        self.inner_steps = inner_steps
        self.reset_inner_state = reset_inner_state
        self.foreach = foreach
        self.meta_optimizer = meta
        self._slow_groups = slow_groups
        self.inner_step_count = 0
        self.meta_step_count = 0
        self._steps_in_iteration = 0
        self._losses_finite: Tensor | None = None  # running AND over this iteration's losses
        super().__init__(inner)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a param group to the inner optimizer, with its slow weights in a new meta group."""
        super().add_param_group(param_group)
        for group in self.inner.param_groups[len(self._slow_groups):]:  # new inner groups
            slow = _slow_copy(group["params"])
            self._slow_groups.append(slow)
            self.meta_optimizer.add_param_group({"params": slow})

    def meta_parameters(self) -> Iterator[Tensor]:
        """The slow weights θ_meta, in the order of the inner optimizer's parameters."""
        for slow in self._slow_groups:
            yield from slow

    def step(self, closure: Callable[[], Tensor] | None = None) -> Tensor | None:
        """One inner step; after every ``inner_steps``-th one, the meta step too.

        With a closure, the losses it returns are checked (without a host sync) at the meta step.
        """
        loss = self.inner.step(closure)
        self.inner_step_count += 1
        self._steps_in_iteration += 1
        if isinstance(loss, Tensor):
            finite = loss.detach().isfinite().all()
            self._losses_finite = finite if self._losses_finite is None else self._losses_finite & finite
        if self._steps_in_iteration >= self.inner_steps:
            self.meta_step()
        return loss

    @torch.no_grad()
    def meta_step(self) -> None:
        """Meta step now: move the slow weights toward the model's, then reset the model to them."""
        fast_groups, slow_groups, frozen_fast, frozen_slow = self._split_frozen()
        explored = [p for group in fast_groups for p in group]
        slow_flat = [s for group in slow_groups for s in group]
        if self._losses_finite is not None and not bool(self._losses_finite):
            self._restore_and_raise(explored, slow_flat, "a non-finite loss")
        if not all_finite(explored):
            self._restore_and_raise(explored, slow_flat, "non-finite weights")

        apply_meta_step(self.meta_optimizer, slow_groups, fast_groups, self.foreach)
        _copy(explored, slow_flat, self.foreach)
        _copy(frozen_slow, frozen_fast, self.foreach)
        self.meta_step_count += 1
        self._end_iteration()
        if self.reset_inner_state:
            self.inner.state.clear()

    def _split_frozen(self) -> tuple[list[list[Tensor]], list[list[Tensor]], list[Tensor], list[Tensor]]:
        fast_groups, slow_groups, frozen_fast, frozen_slow = [], [], [], []
        for group, slow in zip(self.param_groups, self._slow_groups):
            params = group["params"]
            if all(p.requires_grad for p in params):  # the common case: no list building
                fast_groups.append(params)
                slow_groups.append(slow)
                continue
            fast_groups.append([p for p in params if p.requires_grad])
            slow_groups.append([s for p, s in zip(params, slow) if p.requires_grad])
            frozen_fast += [p for p in params if not p.requires_grad]
            frozen_slow += [s for p, s in zip(params, slow) if not p.requires_grad]
        return fast_groups, slow_groups, frozen_fast, frozen_slow

    def _end_iteration(self) -> None:
        self._steps_in_iteration = 0
        self._losses_finite = None

    def _restore_and_raise(self, explored: list[Tensor], slow: list[Tensor], what: str) -> None:
        _copy(explored, slow, self.foreach)
        self._end_iteration()
        raise NonFiniteError(
            f"ReptileOptimizer: {what} reached meta step {self.meta_step_count + 1}; the meta "
            "weights are untouched and the model was put back on them"
        )

    def _state(self) -> dict[str, Any]:
        return {
            "inner": self.inner.state_dict(),
            "meta_optimizer": self.meta_optimizer.state_dict(),
            "meta_params": [list(slow) for slow in self._slow_groups],
            "inner_steps": self.inner_steps,
            "inner_step_count": self.inner_step_count,
            "meta_step_count": self.meta_step_count,
            "steps_in_iteration": self._steps_in_iteration,
        }

    def _load_state(self, state_dict: dict[str, Any]) -> None:
        keys = ("inner", "meta_optimizer", "meta_params", "inner_step_count", "meta_step_count",
                "steps_in_iteration")
        self._require_keys(state_dict, keys, "ReptileOptimizer")
        saved = state_dict["meta_params"]
        if [len(g) for g in saved] != [len(g) for g in self._slow_groups]:
            raise ValueError(
                "Invalid ReptileOptimizer state_dict: meta_params group sizes "
                f"{[len(g) for g in saved]} do not match this optimizer's "
                f"{[len(g) for g in self._slow_groups]}"
            )
        for saved_group, slow in zip(saved, self._slow_groups):
            for src, dst in zip(saved_group, slow):
                if src.shape != dst.shape:
                    raise ValueError(
                        "Invalid ReptileOptimizer state_dict: a meta parameter of shape "
                        f"{tuple(src.shape)} does not match {tuple(dst.shape)}"
                    )
        self.inner.load_state_dict(state_dict["inner"])
        self.meta_optimizer.load_state_dict(state_dict["meta_optimizer"])
        with torch.no_grad():
            for saved_group, slow in zip(saved, self._slow_groups):
                for src, dst in zip(saved_group, slow):
                    dst.copy_(src)
        self.inner_step_count = int(state_dict["inner_step_count"])
        self.meta_step_count = int(state_dict["meta_step_count"])
        self._steps_in_iteration = int(state_dict["steps_in_iteration"])

    def __repr__(self) -> str:
        return (
            f"ReptileOptimizer(inner={type(self.inner).__name__}, inner_steps={self.inner_steps}, "
            f"meta_optimizer={type(self.meta_optimizer).__name__}"
            f"(lr={self.meta_optimizer.param_groups[0]['lr']}), "
            f"reset_inner_state={self.reset_inner_state})"
        )


def is_plain_sgd(optimizer: Optimizer) -> bool:
    """True when ``optimizer.step()`` on the pseudo-gradient is exactly a lerp per group."""
    if type(optimizer) is not SGD:
        return False
    return all(
        g["momentum"] == 0 and g["weight_decay"] == 0 and not g["nesterov"] and not g["maximize"]
        for g in optimizer.param_groups
    )


@torch.no_grad()
def apply_meta_step(
    meta_optimizer: Optimizer,
    meta_groups: list[list[Tensor]],
    target_groups: list[list[Tensor]],
    foreach: bool | None = None,
) -> None:
    """Step ``meta_optimizer`` (over ``meta_groups``) with the pseudo-gradient meta − target.

    For plain SGD this is a fused lerp that needs no gradient buffers; any other optimizer gets
    ``.grad = meta − target`` on each meta tensor, and the gradients are freed afterwards.
    """
    if is_plain_sgd(meta_optimizer):
        update = _single_tensor_reptile_update if foreach is False else _multi_tensor_reptile_update
        for meta, target, group in zip(meta_groups, target_groups, meta_optimizer.param_groups):
            if meta:  # the groups match by construction: skip reptile_update's argument checks
                update(meta, target, float(group["lr"]))
        # The lerp stands in for meta_optimizer.step(); tell its LR schedulers so.
        meta_optimizer._opt_called = True  # type: ignore[attr-defined]
        return
    for meta, target in zip(meta_groups, target_groups):
        for m, t in zip(meta, target):
            m.grad = m - t
    meta_optimizer.step()
    for meta in meta_groups:
        for m in meta:
            m.grad = None


def _slow_copy(params: Iterable[Tensor]) -> list[Tensor]:
    return [p.detach().clone(memory_format=torch.preserve_format) for p in params]


def _copy(dst: list[Tensor], src: list[Tensor], foreach: bool | None) -> None:
    if not dst:
        return
    if foreach is None or foreach:
        torch._foreach_copy_(dst, src)
    else:
        for d, s in zip(dst, src):
            d.copy_(s)
