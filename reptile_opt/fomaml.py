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
from typing import Any, overload

import torch
from torch import Tensor, nn
from torch.optim import SGD, Optimizer

from ._checks import MetaOptimizerFactory, check_built_meta_optimizer, check_meta_optimizer_factory, check_rate
from ._state_codec import WrapperState
from ._tensors import local_tensors
from ._wrapper import MetaWrapper, StepOutcome, check_inner

__all__ = ["FirstOrderMAML"]


class FirstOrderMAML(MetaWrapper):
    """First-order MAML over any inner optimizer; ``step()`` once per support or query backward.

    Args:
        inner: the optimizer of the inner loop (any ``torch.optim.Optimizer``); its
            ``param_groups`` are shared, so schedulers on this optimizer schedule α.
        inner_steps: L, the support steps per meta-iteration (an int ≥ 1).
        meta_lr: β ≥ 0 (finite), the lr of the default meta optimizer ``SGD(lr=meta_lr)``
            (default 1.0; refused beside ``meta_optimizer``, whose factory sets its own lr).
        meta_optimizer: a factory ``params -> Optimizer`` for the meta step, called with one
            param group per inner param group (the same parameters), e.g.
            ``functools.partial(torch.optim.Adam, lr=1e-3)``. Default: ``SGD(lr=meta_lr)``.
            Groups added later (``add_param_group``) get a meta group too.
        reset_inner_state: a fresh inner optimizer after every meta-iteration, taken or
            skipped (its state and the counters its step keeps in the param groups), so each
            task starts the inner optimizer afresh.
        on_nonfinite: what a non-finite meta-gradient (the query gradient at θ'), closure loss
            or, given ``module``, buffer does at the meta step: ``"raise"`` a
            ``NonFiniteError``, or ``"skip"`` the meta step, counted in ``skipped_steps``.
            Either way the parameters are back on θ⁰, inner optimizer state holding non-finite
            values is dropped and the module's buffers are put back.
        check_finite: check at all (one fused norm and one host sync per meta step).
        max_consecutive_skips: with ``"skip"``, this many meta-iterations in a row may be
            skipped; the next non-finite one raises.
        module: the model being trained, whose buffers are saved at the start of each
            meta-iteration and put back when it is skipped. Without it they follow the inner
            trajectory.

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

    ``last_outcome`` is ``StepOutcome.ACCUMULATING`` after an inner step, ``STEPPED`` or
    ``SKIPPED`` after the meta step.
    """

    KEY = "fomaml"
    # torch.amp.GradScaler calls every step() with grad_scale and found_inf set (_scaler_skipped),
    # so a step it skips is seen: last_outcome says SKIPPED, and in_query_step says which batch
    # (support or query) the loop gives next.
    _step_supports_amp_scaling = True
    NESTING_HINT = "wrap the plain inner optimizer once"

    def __init__(
        self,
        inner: Optimizer,
        inner_steps: int,
        meta_lr: float | None = None,
        *,
        meta_optimizer: MetaOptimizerFactory | None = None,
        reset_inner_state: bool = False,
        on_nonfinite: str = "raise",
        check_finite: bool = True,
        max_consecutive_skips: int = 10,
        module: nn.Module | None = None,
    ) -> None:
        check_inner(inner)
        if meta_lr is not None and meta_optimizer is not None:
            raise ValueError(f"Invalid meta_lr: {meta_lr} is the default meta optimizer's lr; with meta_optimizer=, "
                             f"set the lr in its factory, e.g. functools.partial(torch.optim.SGD, lr={meta_lr})")
        meta_lr = check_rate("meta_lr", 1.0 if meta_lr is None else meta_lr)
        check_meta_optimizer_factory(meta_optimizer)
        super().__init__(inner, inner_steps, reset_inner_state=reset_inner_state, on_nonfinite=on_nonfinite,
                         check_finite=check_finite, max_consecutive_skips=max_consecutive_skips, module=module)
        groups = [{"params": list(group["params"])} for group in inner.param_groups]
        self.meta_optimizer = SGD(groups, lr=meta_lr) if meta_optimizer is None else \
            check_built_meta_optimizer(meta_optimizer(groups), groups)
        self._start: list[Tensor] | None = None  # θ⁰ of the current meta-iteration

    def _adopt_group(self, index: int, group: dict[str, Any]) -> None:
        """A new group steps in the meta optimizer too (mid-iteration it joins at the next one)."""
        self.meta_optimizer.add_param_group({"params": list(group["params"])})

    def meta_parameters(self) -> Iterator[Tensor]:
        """θ⁰: the current meta-iteration's starting point (the parameters themselves between
        meta-iterations), in the order of the inner optimizer's parameters."""
        yield from (self._start if self._start is not None else self._params())

    @property
    def in_query_step(self) -> bool:
        """Whether the next ``step()`` is the meta step (L inner steps are done)."""
        return self._steps_in_iteration == self.inner_steps

    @overload
    def step(self, closure: None = None) -> None: ...

    @overload
    def step(self, closure: Callable[[], float]) -> float: ...

    def step(self, closure: Callable[[], float] | None = None) -> float | None:
        """An inner step on the current (support) gradient, or, after L of them, the meta step."""
        if self._scaler_skipped():  # not a step: the loop gives this place in the task a batch again
            return None
        if self.in_query_step:
            loss = None
            if closure is not None:
                with torch.enable_grad():
                    loss = closure()
                self._note_loss(loss)
            self.meta_step()
            return loss
        self._adopt_new_groups()
        if self._steps_in_iteration == 0:
            self._begin_update()
            with torch.no_grad():
                self._start = [p.detach().clone() for p in self._params()]
        loss = self._inner_step(closure)
        self._note_loss(loss)
        self._steps_in_iteration += 1
        self.inner_step_count += 1
        self.last_outcome = StepOutcome.ACCUMULATING
        return loss

    @torch.no_grad()
    def meta_step(self) -> None:
        """θ ← θ⁰, then the meta optimizer's step on the gradient the parameters hold."""
        if self._start is None:
            raise RuntimeError("FirstOrderMAML: meta_step() before any inner step of the meta-iteration")
        params = self._params()
        torch._foreach_copy_(local_tensors(params[:len(self._start)]), local_tensors(self._start))
        bad = None
        if self.check_finite:
            bad = self._non_finite([p.grad for p in params if p.grad is not None], "a non-finite meta-gradient")
        self._start = None
        if bad is not None:
            self._end_iteration(taken=False)
            self._skip_or_raise(bad, self.meta_step_count, "the parameters are back on θ⁰ and inner optimizer "
                                                           "state holding non-finite values was reset")
            return
        self.meta_optimizer.step()
        self._end_iteration(taken=True)
        self._stepped()

    def _state(self) -> WrapperState:
        start = self._start or []
        meta, found = self._meta_state_dict()
        return WrapperState(
            header={**self._counters_header(), "meta_placeholders": found},
            # θ⁰ mid-iteration; between iterations the parameters stand in, so the keys never change
            per_param=[{"start": (start[i] if i < len(start) else p).detach().clone()}
                       for i, p in enumerate(self._params())],
            meta=meta,
        )

    def _check_state(self, own: WrapperState) -> None:
        owner = type(self).__name__
        self._check_counters(own, last=self.inner_steps)
        steps = own.header["steps_in_iteration"]
        start = [entry["start"] for entry in own.per_param if "start" in entry]
        if steps > 0 and not start:
            raise ValueError(f"Invalid {owner} state_dict: steps_in_iteration {steps} into a meta-iteration "
                             f"of {self.inner_steps}, without its θ⁰ (start)")
        if not all(isinstance(s, Tensor) for s in start) or \
                [tuple(s.shape) for s in start] != [tuple(p.shape) for p in self._params()[:len(start)]]:
            raise ValueError(f"Invalid {owner} state_dict: start (θ⁰) does not match the parameters' shapes")

    def _load_state(self, own: WrapperState) -> None:
        self._load_counters(own)
        start = [(entry["start"], p) for entry, p in zip(own.per_param, self._params(), strict=True)
                 if "start" in entry]
        self._start = [s.to(p.device, p.dtype, copy=True) for s, p in start] if self._steps_in_iteration else None

    def __repr__(self) -> str:
        return (f"FirstOrderMAML(inner={type(self.inner).__name__}, inner_steps={self.inner_steps}, "
                f"meta_optimizer={type(self.meta_optimizer).__name__})")
