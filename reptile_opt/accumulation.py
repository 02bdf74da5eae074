"""GradientAccumulation: the supplement's baseline as an optimizer wrapper.

Gradients of N micro-batches are summed by autograd; every N-th ``step()`` divides them by N
and steps the inner optimizer once. For N equal micro-batches of a mean loss this is exactly
one inner step on their concatenation. (To reproduce summed gradients, multiply lr by N.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from ._checks import check_count
from ._wrapper import WrappedOptimizer, check_inner, wrapped_chain

__all__ = ["GradientAccumulation"]


class GradientAccumulation(WrappedOptimizer):
    """Step ``inner`` once per ``accumulation_steps`` calls of ``step()``, on the mean gradient.

    ``zero_grad()`` only clears gradients at the start of an accumulation window, so the usual
    ``zero_grad(); loss.backward(); step()`` loop accumulates without changes.
    """

    def __init__(self, inner: Optimizer, accumulation_steps: int) -> None:
        check_inner(inner)
        if any(isinstance(o, GradientAccumulation) for o in wrapped_chain(inner)):
            raise TypeError(
                "Invalid inner optimizer: a GradientAccumulation cannot be nested in another; "
                "wrap the plain inner optimizer once, with accumulation_steps the product"
            )
        check_count("accumulation_steps", accumulation_steps)
        self.accumulation_steps = accumulation_steps
        self.micro_step_count = 0  # micro-batches accumulated in the current window
        super().__init__(inner)

    def zero_grad(self, set_to_none: bool = True) -> None:
        if self.micro_step_count == 0:
            self.inner.zero_grad(set_to_none=set_to_none)

    def step(self, closure: Callable[[], Tensor] | None = None) -> Tensor | None:
        """Accumulate one micro-batch; on every ``accumulation_steps``-th call, step ``inner``.

        A closure (torch.optim's contract: it clears the gradients through this optimizer's
        ``zero_grad``, computes the loss, backpropagates and returns it) is evaluated once on
        the window's first micro-batches; on the last one it is forwarded to the inner
        optimizer, so closure-based optimizers such as LBFGS work. The inner optimizer's first
        evaluation sees the mean gradient of the whole window (exactly one step on the
        concatenated micro-batches when it evaluates once, e.g. LBFGS with ``max_iter=1``);
        re-evaluations at new points (LBFGS's later iterations and line search) can only see
        the last micro-batch, whose gradient they get alone.
        """
        if self.micro_step_count + 1 < self.accumulation_steps:
            loss = None
            if closure is not None:
                with torch.enable_grad():
                    loss = closure()
            self.micro_step_count += 1
            return loss
        if closure is None:
            self._average_grads()
            loss = self.inner.step()
        else:
            loss = self.inner.step(self._window_closure(closure))
        self.micro_step_count = 0
        return loss

    def _window_closure(self, closure: Callable[[], Tensor]) -> Callable[[], Tensor]:
        evaluations = 0

        def window_closure() -> Tensor:
            nonlocal evaluations
            if evaluations:  # a re-evaluation: the window's earlier gradients are stale here
                self.inner.zero_grad()
            with torch.enable_grad():
                loss = closure()
            if not evaluations:
                self._average_grads()
            evaluations += 1
            return loss

        return window_closure

    def _average_grads(self) -> None:
        grads = [p.grad for p in self._params() if p.grad is not None]
        if grads:
            torch._foreach_div_(grads, float(self.accumulation_steps))

    def _params(self) -> list[Tensor]:
        return [p for g in self.param_groups for p in g["params"]]

    def _state(self) -> dict[str, Any]:
        # Mid-window, the gradients summed so far are part of the state: resuming needs them.
        grads = [p.grad for p in self._params()] if self.micro_step_count else []
        return {
            "inner": self.inner.state_dict(),
            "accumulation_steps": self.accumulation_steps,
            "micro_step_count": self.micro_step_count,
            "accumulated_grads": grads,
        }

    def _load_state(self, state_dict: dict[str, Any]) -> None:
        keys = ("inner", "micro_step_count", "accumulated_grads")
        self._require_keys(state_dict, keys, "GradientAccumulation")
        grads = state_dict["accumulated_grads"]
        params = self._params()
        if grads and len(grads) != len(params):
            raise ValueError(
                f"Invalid GradientAccumulation state_dict: {len(grads)} accumulated gradients "
                f"for {len(params)} parameters"
            )
        self.inner.load_state_dict(state_dict["inner"])
        self.micro_step_count = int(state_dict["micro_step_count"])
        if grads:  # saved only in the middle of a window
            for p, g in zip(params, grads, strict=True):
                p.grad = None if g is None else g.to(device=p.device, dtype=p.dtype, copy=True)

    def __repr__(self) -> str:
        return (
            f"GradientAccumulation(inner={type(self.inner).__name__}, "
            f"accumulation_steps={self.accumulation_steps})"
        )
