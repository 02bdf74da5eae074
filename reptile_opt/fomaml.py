"""FirstOrderMAML: first-order MAML (Finn et al. 2017, §5.2) as a torch.optim optimizer wrapper.

Per meta-iteration on one task: from θ⁰, ``inner_steps`` = L steps of the inner optimizer on
support data reach θ'; the query loss's gradient at θ', ∇L_query(θ'), is the first-order
meta-gradient (MAML's second-order terms dropped); the parameters go back to θ⁰ and the meta
optimizer steps with that gradient:

    θ' = inner^L(θ⁰; support),   θ⁰ ← meta_step(θ⁰, ∇L_query(θ')).

Every backward pass is the loop's, as with ``ReptileOptimizer``: call ``step()`` once per
backward, L + 1 times per meta-iteration (L support batches, then the query batch).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor
from torch.optim import SGD, Optimizer

from ._checks import check_bool, check_built_meta_optimizer, check_count, check_meta_optimizer_factory, check_rate
from ._wrapper import WrappedOptimizer, check_inner, wrapped_chain

__all__ = ["FirstOrderMAML"]

MetaOptimizerFactory = Callable[[list[dict[str, Any]]], Optimizer]


class FirstOrderMAML(WrappedOptimizer):
    """First-order MAML over any inner optimizer; ``step()`` once per support or query backward.

    Args:
        inner: the optimizer of the inner loop (any ``torch.optim.Optimizer``); its
            ``param_groups`` are shared, so schedulers on this optimizer schedule α.
        inner_steps: L, the support steps per meta-iteration (an int ≥ 1).
        meta_lr: β ≥ 0 (finite), the lr of the default meta optimizer ``SGD(lr=meta_lr)``.
        meta_optimizer: a factory ``params -> Optimizer`` for the meta step, called with one
            param group per inner param group (the same parameters), e.g.
            ``functools.partial(torch.optim.Adam, lr=1e-3)``. Default: ``SGD(lr=meta_lr)``.
        reset_inner_state: clear the inner optimizer's state after every meta step, so each
            task starts the inner optimizer afresh.

    In a meta-iteration, calls 1 to L of ``step()`` are inner steps (the first one keeps θ⁰,
    the parameters its gradient was taken at), and call L + 1 restores θ⁰ and lets the meta
    optimizer step on the gradient then held: the query loss's at θ'. ``zero_grad()`` between
    the calls is the loop's, as usual::

        opt = FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=1e-2), inner_steps=2, meta_lr=0.1)
        for support, query in tasks:
            for batch in [support] * 2 + [query]:
                opt.zero_grad()
                loss_fn(model, batch).backward()
                opt.step()

    Buffers (BatchNorm running statistics) follow the inner trajectory; they are not restored.
    """

    def __init__(
        self,
        inner: Optimizer,
        inner_steps: int,
        meta_lr: float = 1.0,
        *,
        meta_optimizer: MetaOptimizerFactory | None = None,
        reset_inner_state: bool = False,
    ) -> None:
        check_inner(inner)
        if any(isinstance(o, FirstOrderMAML) for o in wrapped_chain(inner)):
            raise TypeError("Invalid inner optimizer: a FirstOrderMAML cannot be nested in another")
        inner_steps = check_count("inner_steps", inner_steps)
        meta_lr = check_rate("meta_lr", meta_lr)
        check_bool("reset_inner_state", reset_inner_state)
        check_meta_optimizer_factory(meta_optimizer)
        groups = [{"params": list(group["params"])} for group in inner.param_groups]
        meta = SGD(groups, lr=meta_lr) if meta_optimizer is None else \
            check_built_meta_optimizer(meta_optimizer(groups), groups)
        self.inner_steps = inner_steps
        self.reset_inner_state = reset_inner_state
        self.meta_optimizer = meta
        self.inner_step_count = 0
        self.meta_step_count = 0
        self._steps_in_iteration = 0  # inner steps taken in the current meta-iteration
        self._start: list[Tensor] | None = None  # θ⁰ of the current meta-iteration
        super().__init__(inner)

    def _params(self) -> list[Tensor]:
        return [p for group in self.inner.param_groups for p in group["params"]]

    def meta_parameters(self) -> Iterator[Tensor]:
        """θ⁰: the current meta-iteration's starting point (the parameters themselves between
        meta-iterations), in the order of the inner optimizer's parameters."""
        yield from (self._start if self._start is not None else self._params())

    @property
    def in_query_step(self) -> bool:
        """Whether the next ``step()`` is the meta step (L inner steps are done)."""
        return self._steps_in_iteration == self.inner_steps

    def step(self, closure: Callable[[], Tensor] | None = None) -> Tensor | None:
        """An inner step on the current (support) gradient, or, after L of them, the meta step."""
        if self.in_query_step:
            loss = None
            if closure is not None:
                with torch.enable_grad():
                    loss = closure()
            self.meta_step()
            return loss
        if self._steps_in_iteration == 0:
            with torch.no_grad():
                self._start = [p.detach().clone() for p in self._params()]
        loss = self.inner.step(closure)
        self._steps_in_iteration += 1
        self.inner_step_count += 1
        return loss

    @torch.no_grad()
    def meta_step(self) -> None:
        """θ ← θ⁰, then the meta optimizer's step on the gradient the parameters hold."""
        if self._start is None:
            raise RuntimeError("FirstOrderMAML: meta_step() before any inner step of the meta-iteration")
        torch._foreach_copy_(self._params(), self._start)
        self.meta_optimizer.step()
        self._start = None
        self._steps_in_iteration = 0
        self.meta_step_count += 1
        if self.reset_inner_state:
            self.inner.state.clear()

    def _state(self) -> dict[str, Any]:
        return {"inner": self.inner.state_dict(), "meta": self.meta_optimizer.state_dict(),
                "inner_step_count": self.inner_step_count, "meta_step_count": self.meta_step_count,
                "steps_in_iteration": self._steps_in_iteration,
                "start": None if self._start is None else [s.clone() for s in self._start]}

    def _load_state(self, state_dict: dict[str, Any]) -> None:
        # Checkpoints of the recipes' earlier FirstOrderMAML hold only "inner" and "meta", at a
        # meta-iteration boundary: the counters start at 0 there.
        self._require_keys(state_dict, ("inner", "meta"), "FirstOrderMAML")
        start = state_dict.get("start")
        steps = int(state_dict.get("steps_in_iteration", 0))
        if (start is None) != (steps == 0) or not 0 <= steps <= self.inner_steps:
            raise ValueError(f"Invalid FirstOrderMAML state_dict: {steps} inner steps into a meta-iteration "
                             f"of {self.inner_steps}, with{'out' if start is None else ''} its θ⁰")
        params = self._params()
        if start is not None and [tuple(s.shape) for s in start] != [tuple(p.shape) for p in params]:
            raise ValueError("Invalid FirstOrderMAML state_dict: θ⁰ does not match the parameters' shapes")
        self.inner.load_state_dict(state_dict["inner"])
        self.meta_optimizer.load_state_dict(state_dict["meta"])
        self.inner_step_count = int(state_dict.get("inner_step_count", 0))
        self.meta_step_count = int(state_dict.get("meta_step_count", 0))
        self._steps_in_iteration = steps
        self._start = None if start is None else [s.to(p.device, p.dtype) for s, p in zip(start, params, strict=True)]

    def __repr__(self) -> str:
        return (f"FirstOrderMAML(inner={type(self.inner).__name__}, inner_steps={self.inner_steps}, "
                f"meta_optimizer={type(self.meta_optimizer).__name__})")

