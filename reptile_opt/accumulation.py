"""GradientAccumulation: the supplement's baseline as an optimizer wrapper.

Gradients of N micro-batches are summed by autograd; every N-th ``step()`` divides them by N
and steps the inner optimizer once. For N equal micro-batches of a mean loss this is exactly
one inner step on their concatenation. (To reproduce summed gradients, multiply lr by N.)
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any, overload

import torch
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.optim import Optimizer

from ._checks import check_count
from ._state_codec import WrapperState, check_saved_count
from ._tensors import local_tensors
from ._wrapper import StepOutcome, WrappedOptimizer

__all__ = ["GradientAccumulation"]


class _NonFiniteWindow(Exception):
    """Raised inside a closure to stop the inner optimizer before it steps on a bad window."""


class GradientAccumulation(WrappedOptimizer):
    """Step ``inner`` once per ``accumulation_steps`` calls of ``step()``, on the mean gradient.

    ``zero_grad()`` only clears gradients at the start of an accumulation window, so the usual
    ``zero_grad(); loss.backward(); step()`` loop accumulates without changes. Under DDP, wrap
    each micro-batch's forward and backward in ``accumulate(ddp_model)``, so gradients are
    all-reduced once per window, on its last micro-batch, as nanoGPT does::

        for batch in loader:
            with opt.accumulate(ddp_model):
                loss_fn(ddp_model, batch).backward()
            opt.step()
            opt.zero_grad()

    Args:
        inner: the optimizer that steps once per window (any ``torch.optim.Optimizer``).
        accumulation_steps: N, the micro-batches per window (an int ≥ 1).
        on_nonfinite: what non-finite gradients (or a closure's non-finite loss) at the window's
            end do: ``"raise"`` a ``NonFiniteError``, or ``"skip"`` the window, counted in
            ``skipped_steps``. Either way the window's gradients are discarded, the weights and
            inner state are untouched, and the next ``step()`` starts a new window.
        check_finite: check at all (one fused norm over the gradients and one host sync per
            window); ``False`` steps on whatever the gradients hold.
        max_consecutive_skips: with ``"skip"``, this many windows in a row may be skipped; the
            next non-finite one raises.
        module: the model being trained, whose buffers (BatchNorm running statistics) are
            checked at the window's end and put back to their values at its start when it is
            skipped or raises.

    ``last_outcome`` is ``StepOutcome.ACCUMULATING`` inside a window, ``STEPPED`` when the inner
    optimizer stepped, ``SKIPPED`` when the window was dropped.

    Under a ``torch.amp.GradScaler``, call ``scaler.step(opt)`` and ``scaler.update()`` at every
    micro-batch, as without accumulation: the window's sum is unscaled once, at its end. A
    window with an overflowing micro-batch is dropped uncounted (the scaler lowers the scale),
    and so is one inside which the scale grew (its micro-batches were summed at different
    scales: keep the scaler's ``growth_interval``, 2000 by default, well above N). Call
    ``scaler.unscale_(opt)`` (to clip) only on the window's last micro-batch.
    """

    KEY = "accumulation"
    STATE_KEYS = ("accumulation_steps", "micro_step_count", "window_count", "no_grad")
    # torch.amp.GradScaler then calls every step() with ``grad_scale`` and ``found_inf`` set
    # instead of unscaling the gradients itself, which would unscale the window's sum so far
    # again at every micro-batch: the window is unscaled once, at its end.
    _step_supports_amp_scaling = True
    UPDATE = "accumulation window"
    NESTING_HINT = "wrap the plain inner optimizer once, with accumulation_steps the product"

    def __init__(self, inner: Optimizer, accumulation_steps: int, *, on_nonfinite: str = "raise",
                 check_finite: bool = True, max_consecutive_skips: int = 10, module: nn.Module | None = None) -> None:
        accumulation_steps = check_count("accumulation_steps", accumulation_steps)
        super().__init__(inner, on_nonfinite=on_nonfinite, check_finite=check_finite,
                         max_consecutive_skips=max_consecutive_skips, module=module)
        self.accumulation_steps = accumulation_steps
        self.micro_step_count = 0  # micro-batches accumulated in the current window
        self.window_count = 0  # windows whose inner step was taken
        self._scales: list[Tensor] = []  # a GradScaler's scale at each of the window's steps
        self._found_inf: Tensor | None = None  # its inf/NaN flags over the window, summed (on device)

    @property
    def _in_update(self) -> bool:
        return self.micro_step_count > 0

    @property
    def last_micro_step(self) -> bool:
        """Whether the next ``step()`` ends the window (and steps ``inner``)."""
        return self.micro_step_count + 1 >= self.accumulation_steps

    def zero_grad(self, set_to_none: bool = True) -> None:
        if self.micro_step_count == 0:
            self.inner.zero_grad(set_to_none=set_to_none)

    @contextlib.contextmanager
    def accumulate(self, model: nn.Module) -> Iterator[None]:
        """The context of one micro-batch's forward and backward passes.

        For a ``DistributedDataParallel`` model it is ``model.no_sync()`` on all but the window's
        last micro-batch, so the gradients are all-reduced once per window (the summed gradient,
        averaged over ranks: the same mean as syncing every micro-batch). For any other model it
        does nothing.
        """
        if isinstance(model, DistributedDataParallel) and not self.last_micro_step:
            with model.no_sync():
                yield
        else:
            yield

    @overload
    def step(self, closure: None = None) -> None: ...

    @overload
    def step(self, closure: Callable[[], float]) -> float: ...

    def step(self, closure: Callable[[], float] | None = None) -> float | None:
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
        self._adopt_new_groups()
        if self.micro_step_count == 0:
            self._begin_update()
            self._scales, self._found_inf = [], None
        self._note_scaler()
        if not self.last_micro_step:
            loss = None
            if closure is not None:
                with torch.enable_grad():
                    loss = closure()
                self._note_loss(loss)
            self.micro_step_count += 1
            self.last_outcome = StepOutcome.ACCUMULATING
            return loss
        if self._scaler_skips_window():
            return None
        try:
            if closure is None:
                self._end_window()
                loss = self._inner_step()
            else:
                loss = self._inner_step(self._window_closure(closure))
        except _NonFiniteWindow as bad:
            self._skip_window(str(bad))
            return None
        self.micro_step_count = 0
        self.window_count += 1
        self._stepped()
        return loss

    def _end_window(self) -> None:
        """The window's mean gradient, checked: raises _NonFiniteWindow for a bad window."""
        seen: set[int] = set()
        grads = []
        for p in self._params():  # a parameter in two groups (or twice in one) is divided once
            if p.grad is not None and id(p) not in seen:
                seen.add(id(p))
                grads.append(p.grad)
        if self.check_finite:
            bad = self._non_finite(grads, "non-finite gradients")
            if bad is not None:
                raise _NonFiniteWindow(bad)
        local = local_tensors(grads)  # DTensor gradients (FSDP2): each rank's shards
        # the scaler's scale, unless the loop unscaled the window itself (or no scaler steps it)
        scaled = bool(self._scales) and self.__dict__.get("grad_scale") is not None
        divisor = float(self.accumulation_steps) * (float(self._scales[-1]) if scaled else 1.0)
        if local and divisor != 1.0:
            torch._foreach_div_(local, divisor)

    def _note_scaler(self) -> None:
        """Under ``scaler.step(opt)``: the scale and the inf flag of this micro-batch's step."""
        found_inf = self.__dict__.get("found_inf")
        if found_inf is None:
            return
        scale = self.__dict__.get("grad_scale")
        if scale is None:  # scaler.unscale_(opt) ran before this step
            if not self.last_micro_step:
                raise RuntimeError(
                    "GradientAccumulation: scaler.unscale_(opt) in the middle of a window unscales the gradients "
                    "accumulated so far again; unscale on the window's last micro-batch only "
                    "(if opt.last_micro_step: scaler.unscale_(opt))")
        else:
            self._scales.append(scale.detach().clone())
        found = found_inf.detach().clone()
        self._found_inf = found if self._found_inf is None else self._found_inf + found

    def _scaler_skips_window(self) -> bool:
        """A window the GradScaler found overflowing, or whose scale changed inside it (its
        micro-batches' gradients were summed at different scales), is dropped uncounted, as
        the scaler drops a step: the scaler lowers the scale, and the next step() begins a window."""
        if self._found_inf is None:
            return False
        scales = torch.stack(self._scales) if self._scales else None
        mixed = scales is not None and bool((scales != scales[0]).any())
        if not mixed and not bool(self._found_inf):
            return False
        self.inner.zero_grad(set_to_none=True)
        self.micro_step_count = 0
        self.last_outcome = StepOutcome.SKIPPED
        return True

    def restart_window(self) -> None:
        """Discard the window's gradients and micro-batches, counting no skip: the next ``step()``
        begins the window again.

        For a loop that drops a window itself (say, to replay its micro-batches). Under
        ``scaler.step(opt)`` at every micro-batch, a window the scaler found overflowing is
        dropped this way on its own (``last_outcome`` ``SKIPPED``, not counted in
        ``skipped_steps``). The weights and inner state are untouched (no step was taken); the
        module's buffers are the loop's to put back.
        """
        self.inner.zero_grad(set_to_none=True)
        self.micro_step_count = 0
        self.last_outcome = None

    def _skip_window(self, what: str) -> None:
        self.inner.zero_grad(set_to_none=True)
        self.micro_step_count = 0
        self._skip_or_raise(what, self.window_count, "its gradients were discarded and the weights and inner "
                                                     "optimizer state are untouched")

    def _window_closure(self, closure: Callable[[], float]) -> Callable[[], float]:
        evaluations = 0

        def window_closure() -> float:
            nonlocal evaluations
            if evaluations:  # a re-evaluation: the window's earlier gradients are stale here
                self.inner.zero_grad()
            with torch.enable_grad():
                loss = closure()
            if not evaluations:
                self._note_loss(loss)
                self._end_window()  # before the inner optimizer uses the gradients
            evaluations += 1
            return loss

        return window_closure

    def _state(self) -> WrapperState:
        # Mid-window, the gradients summed so far are part of the state: resuming needs them.
        # Between windows zeros stand in, so the keys never change (DCP templates need that).
        params = self._params()
        grads = [{"grad": p.grad if self.micro_step_count and p.grad is not None else torch.zeros_like(p)}
                 for p in params]
        no_grad = [i for i, p in enumerate(params) if p.grad is None] if self.micro_step_count else []
        return WrapperState(
            header={"accumulation_steps": self.accumulation_steps, "micro_step_count": self.micro_step_count,
                    "window_count": self.window_count, "no_grad": no_grad},
            per_param=grads,
        )

    def __getstate__(self) -> dict[str, Any]:
        # Mid-window the sum so far is in the parameters' .grad, which copying or pickling a
        # Parameter does not carry: carried here, so a copy finishes the same window.
        state = super().__getstate__()
        if self.micro_step_count:
            state["_pending_grads"] = [None if p.grad is None else p.grad.detach().clone() for p in self._params()]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        pending = state.pop("_pending_grads", None)
        super().__setstate__(state)
        if pending is not None:
            for p, grad in zip(self._params(), pending, strict=True):
                p.grad = grad

    def _check_state(self, own: WrapperState) -> None:
        owner, header = "GradientAccumulation", own.header
        self._check_equal(header, "accumulation_steps", self.accumulation_steps)
        micro = check_saved_count(header, "micro_step_count", owner)
        check_saved_count(header, "window_count", owner)
        if micro >= self.accumulation_steps:
            raise ValueError(f"Invalid {owner} state_dict: micro_step_count {micro} must be below "
                             f"accumulation_steps {self.accumulation_steps}")
        if not isinstance(header["no_grad"], list):
            raise ValueError(f"Invalid {owner} state_dict: no_grad {header['no_grad']!r} is not a list")
        for entry, p in zip(own.per_param, self._params(), strict=True):
            g = entry.get("grad")
            if g is None:
                continue
            if not isinstance(g, Tensor) or g.shape != p.shape:
                raise ValueError(f"Invalid {owner} state_dict: a grad of shape "
                                 f"{tuple(g.shape) if isinstance(g, Tensor) else type(g).__name__} for a "
                                 f"parameter of shape {tuple(p.shape)}")

    def _load_state(self, own: WrapperState) -> None:
        header = own.header
        self.micro_step_count = int(header["micro_step_count"])
        self.window_count = int(header["window_count"])
        if self.micro_step_count:  # mid-window: the gradients summed so far
            no_grad = set(header["no_grad"])
            for i, (p, entry) in enumerate(zip(self._params(), own.per_param, strict=True)):
                g = None if i in no_grad else entry.get("grad")
                p.grad = None if g is None else g.to(device=p.device, dtype=p.dtype, copy=True)

    def __repr__(self) -> str:
        return (
            f"GradientAccumulation(inner={type(self.inner).__name__}, "
            f"accumulation_steps={self.accumulation_steps})"
        )
