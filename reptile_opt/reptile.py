"""ReptileOptimizer: Reptile meta-learning as a wrapper around any torch.optim optimizer.

Per meta-iteration, starting from the meta weights θ_meta, the wrapped (inner) optimizer takes
L steps to the explored weights θᴸ; then the meta optimizer takes one step on the meta weights
with the pseudo-gradient θ_meta − θᴸ, and the model is put on the new meta weights. With the
default meta optimizer, ``LerpSGD(lr=β)`` (SGD on the pseudo-gradient), that step is the
interpolation

    θ_meta ← θ_meta + β (θᴸ − θ_meta).
"""

from __future__ import annotations

import contextlib
from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Any, overload

import torch
from torch import Tensor, nn
from torch.distributed import ProcessGroup
from torch.optim import Optimizer
from torch.utils.hooks import RemovableHandle

from ._checks import (
    MetaOptimizerFactory,
    check_bool,
    check_built_meta_optimizer,
    check_meta_optimizer_factory,
    check_rate,
)
from ._compile import eager
from ._state_codec import WrapperState
from ._tensors import (
    Layout,
    common_device_and_dtype,
    copy_,
    layout,
    local_tensors,
    meta_copy,
    meta_dtype,
    poisoned_state,
    regroup,
    sharded,
)
from ._wrapper import MetaWrapper, StepOutcome, WrappedOptimizer, check_inner
from .distributed import SYNCED, Synced, all_reduce_mean, any_rank, check_process_group
from .functional import all_finite, default_foreach, found_non_finite_
from .lerp_sgd import LerpSGD, apply_meta_step

__all__ = ["ReptileOptimizer"]

MetaStepHook = Callable[["ReptileOptimizer"], None]
SHARDED_LOCAL_MODE = (
    "Invalid process_group: local mode over sharded (FSDP2 / DTensor) parameters is not supported: under "
    "FSDP2 every inner step already reduce-scatters the gradients over the shard group, so there is "
    "no local exploration to average; leave process_group out (synced mode), or DDP with local mode"
)


class ReptileOptimizer(MetaWrapper):
    """Reptile (Nichol et al. 2018) over any inner optimizer; Lookahead is a special case.

    Args:
        inner: the optimizer of the inner loop (any ``torch.optim.Optimizer`` but another
            ``ReptileOptimizer``). Its ``param_groups`` are shared, so schedulers on this
            optimizer schedule α.
        inner_steps: L, the inner steps per meta-iteration (an int ≥ 1).
        meta_lr: β ≥ 0 (finite), the lr of the default meta optimizer ``LerpSGD(lr=meta_lr)``
            (refused beside ``meta_optimizer``, whose factory sets its own lr). The default 0.5
            is the paper's β (timm's Lookahead defaults to 0.5 too). β = 1 with
            ``reset_inner_state=False`` lands on θᴸ at every meta step, which makes the run the
            inner optimizer's own trajectory (plain training, not Reptile); β = 0 never moves.
        meta_optimizer: a factory ``params -> Optimizer`` for the meta step, called with one
            param group of meta weights per inner param group, e.g.
            ``functools.partial(torch.optim.Adam, lr=1e-3)``; it steps on the pseudo-gradient
            θ_meta − θᴸ, set as ``.grad``. Default: ``LerpSGD(lr=meta_lr)``, the same SGD step
            computed as a lerp without gradient buffers.
        reset_inner_state: a fresh inner optimizer after every meta-iteration, taken or
            skipped: its state (momenta, Adam moments) and the counters its step keeps in the
            param groups (LAMB's and Adan's ``step``) are dropped; the hyperparameters stay.
        foreach: multi-tensor kernels in the meta step's lerp and copy; ``None`` (default)
            uses them wherever the meta weights (one device, native tensors) take them, CPU
            included, as ``torch.nn.utils.clip_grad_norm_`` does: the kernels work in place,
            and on CPU they save a Python dispatch per tensor.
        on_nonfinite: what a non-finite loss or explored weight does at the meta step:
            ``"raise"`` a ``NonFiniteError``, or ``"skip"`` the meta-iteration (optax's
            ``apply_if_finite``) and count it in ``skipped_steps``. Either way the model is put
            back on the untouched meta weights, inner optimizer state holding non-finite values
            is dropped and, given ``module``, its buffers are put back, so training can go on.
        check_finite: check the losses and explored weights at all: GradScaler's inf check
            (``torch._amp_foreach_non_finite_check_and_unscale_`` at scale 1, one multi-tensor
            pass) and one host sync per meta step. ``False`` makes the meta step the bare lerp.
        max_consecutive_skips: with ``"skip"``, this many meta-iterations in a row may be
            skipped; the next non-finite one raises.
        master_weights: keep fp32 meta weights for fp16/bf16 parameters (mixed-precision
            "master weights"): θᴸ is upcast at the meta step, so the pseudo-gradient, the meta
            optimizer's state and the lerp are fp32, and the model gets the new meta weights
            rounded to its dtype. Without it a small β·(θᴸ − θ_meta) is lost to bf16's 8-bit
            mantissa. Other parameters are unaffected.
        process_group: left out (``SYNCED``, "synced" mode), communication is left to the
            loop: under DDP the inner gradients are averaged at every inner step and the ranks
            stay identical. A ``torch.distributed`` ProcessGroup (``dist.group.WORLD`` once
            ``init_process_group`` has run) is "local" mode, the local-SGD / DiLoCo scheme:
            each rank explores its own tasks with no communication (a plain model, or DDP
            under ``no_sync()``), and at the meta step θᴸ is averaged over the group in one
            bucketed all-reduce per (device, dtype) before the meta update, so every rank
            takes the same meta step. The non-finite
            check runs on the average, and the closure-loss flags are combined over the
            group in the same all-reduce, so all ranks raise or skip together. Inner
            optimizer state and buffers stay per rank. ``None`` is synced mode once
            ``init_process_group`` has run and a ValueError before it, where it is what
            ``dist.group.WORLD`` is (local mode asked for too early).
        module: the model being trained. Its buffers (BatchNorm running statistics) are saved
            at the start of each meta-iteration, checked for non-finite values at the meta
            step, and put back when a meta-iteration is skipped or raises: a NaN batch's forward
            pass has written them before ``step()`` could see its loss. Without it, buffers are
            not checked or restored.

    ``last_outcome`` says what the last ``step()`` did: ``StepOutcome.ACCUMULATING`` (an inner
    step), ``STEPPED`` (the meta step was taken) or ``SKIPPED``. The wrapper contract
    (param groups, the non-finite policy, the versioned state_dict) is ``WrappedOptimizer``'s.

    Call ``step()`` once per inner step; every ``inner_steps``-th call also does the meta step.
    Wrapping a ``GradientAccumulation``, L counts its windows (the steps it takes).

    **The meta weights follow the model.** Each meta-iteration starts from the parameters as
    they are at its first ``step()``: a write to the parameters between meta-iterations (a
    ``load_state_dict`` after building the optimizer, a clamp, a re-initialisation) is where
    the next one starts, as with torch.optim. A write in the middle of a meta-iteration is part
    of the exploration θᴸ that the meta step moves toward.
    Buffers (BatchNorm running statistics) are not meta-learned: they follow the inner
    trajectory. Parameters with ``requires_grad=False`` sit out the meta step: they are neither
    interpolated nor reset, and their meta copy follows them.
    """

    KEY = "reptile"
    # torch.amp.GradScaler calls every step() with grad_scale and found_inf set (_scaler_skipped),
    # so a step it skips is seen: last_outcome says SKIPPED (it is not an inner step).
    _step_supports_amp_scaling = True
    STATE_KEYS = (*MetaWrapper.STATE_KEYS, "master_weights", "iteration_begun")
    NESTING_HINT = "wrap the plain inner optimizer once (one meta step per inner_steps inner steps)"

    def __init__(
        self,
        inner: Optimizer,
        inner_steps: int,
        meta_lr: float | None = None,
        *,
        meta_optimizer: MetaOptimizerFactory | None = None,
        reset_inner_state: bool = False,
        foreach: bool | None = None,
        on_nonfinite: str = "raise",
        check_finite: bool = True,
        max_consecutive_skips: int = 10,
        process_group: ProcessGroup | Synced | None = SYNCED,
        master_weights: bool = False,
        module: nn.Module | None = None,
    ) -> None:
        check_inner(inner)
        if meta_lr is not None and meta_optimizer is not None:
            raise ValueError(f"Invalid meta_lr: {meta_lr} is the default meta optimizer's lr; with meta_optimizer=, "
                             f"set the lr in its factory, e.g. functools.partial(torch.optim.SGD, lr={meta_lr})")
        meta_lr = check_rate("meta_lr", 0.5 if meta_lr is None else meta_lr)
        check_meta_optimizer_factory(meta_optimizer)
        if foreach is not None:
            check_bool("foreach", foreach)
        check_bool("master_weights", master_weights)
        local_group = check_process_group(process_group)  # None in synced mode
        is_sharded = sharded(p for group in inner.param_groups for p in group["params"])
        if is_sharded and local_group is not None:
            raise ValueError(SHARDED_LOCAL_MODE)
        # Allocated (and the factory checked) before anything changes; filled from the
        # parameters as each meta-iteration begins.
        meta_groups = [meta_copy(group["params"], master_weights) for group in inner.param_groups]
        meta_param_groups = [{"params": weights} for weights in meta_groups]
        if meta_optimizer is None:
            # foreach=None is decided once, on the meta weights as built, so the lerp does not
            # scan the tensors at every meta step (model.to() moves them all alike).
            lerp_foreach = default_foreach([m for g in meta_groups for m in g]) if foreach is None else foreach
            meta: Optimizer = LerpSGD(meta_param_groups, lr=meta_lr, foreach=lerp_foreach)
        else:
            meta = check_built_meta_optimizer(meta_optimizer(meta_param_groups), meta_param_groups)
        super().__init__(inner, inner_steps, reset_inner_state=reset_inner_state, on_nonfinite=on_nonfinite,
                         check_finite=check_finite, max_consecutive_skips=max_consecutive_skips, module=module)

        self.foreach = foreach
        self.process_group = local_group
        self.master_weights = master_weights
        self.meta_optimizer = meta
        self._meta_groups = meta_groups
        self._sharded = is_sharded  # DTensor parameters (FSDP2): the meta step works on local shards
        # The meta weights' layout, or None until _follow_params next looks (only this class
        # moves them).
        self._meta_layout: Layout | None = None
        self._begun = False  # the meta weights hold this meta-iteration's start
        self._meta_step_pre_hooks: OrderedDict[int, MetaStepHook] = OrderedDict()
        self._meta_step_post_hooks: OrderedDict[int, MetaStepHook] = OrderedDict()

    def meta_parameters(self) -> Iterator[Tensor]:
        """The meta weights θ_meta, in the order of the inner optimizer's parameters (between
        meta-iterations, the parameters' values: where the next one starts)."""
        if not self._begun:
            self._adopt_new_groups()
            self._follow_params()
            self._take_start()
        for weights in self._meta_groups:
            yield from weights

    def register_meta_step_pre_hook(self, hook: MetaStepHook) -> RemovableHandle:
        """Call ``hook(self)`` before each meta step (before the finiteness check)."""
        handle = RemovableHandle(self._meta_step_pre_hooks)
        self._meta_step_pre_hooks[handle.id] = hook
        return handle

    def register_meta_step_post_hook(self, hook: MetaStepHook) -> RemovableHandle:
        """Call ``hook(self)`` after each meta step taken (not after a skipped one).

        The place to step a scheduler of β once per meta step:
        ``opt.register_meta_step_post_hook(lambda opt: beta_scheduler.step())``.
        """
        handle = RemovableHandle(self._meta_step_post_hooks)
        self._meta_step_post_hooks[handle.id] = hook
        return handle

    def sync_lookahead(self) -> None:
        """End the meta-iteration now, with a meta step on the inner steps taken so far (none:
        nothing happens), so the model holds the meta weights. timm's train loop calls it at the
        end of every epoch, before validating and saving, as for its Lookahead."""
        self.meta_step()

    @contextlib.contextmanager
    def swap_meta_weights(self) -> Iterator[None]:
        """Put the model on the meta weights θ_meta for the ``with`` block, then back, exactly.

        For evaluating (or saving) the meta weights in the middle of a meta-iteration without
        ending it: ``with opt.swap_meta_weights(): evaluate(model)``. On leaving the block,
        an exception included, the trainable parameters get their explored values back bit
        for bit, so training continues as if the block had not run. It costs one temporary
        copy of the trainable parameters. Between meta-iterations the model already holds the
        meta weights, and nothing is swapped. Buffers (BatchNorm running statistics) are not
        swapped: they are not meta-learned and stay as the inner trajectory left them, so
        the block sees them as they are and anything it changes in them stays changed (use
        ``model.eval()`` inside). Parameters with ``requires_grad=False`` keep their values.
        Stepping this optimizer (or its inner one) inside the block raises ``RuntimeError``.
        """
        explored: list[Tensor] = []
        saved: list[Tensor] = []
        foreach = self.foreach is not False  # _foreach_copy_ takes mixed devices and dtypes too
        if self._begun:
            with torch.no_grad():
                self._adopt_new_groups()
                self._follow_params()
                explored_groups, meta_groups = self._trainable_groups()
                explored = _flat(explored_groups)
                meta_flat = _flat(meta_groups)
                if self._sharded:
                    explored, meta_flat = local_tensors(explored), local_tensors(meta_flat)
                saved = [p.detach().clone(memory_format=torch.preserve_format) for p in explored]
                copy_(explored, meta_flat, foreach)

        def refuse(*_: Any) -> None:
            raise RuntimeError(
                f"{type(self).__name__}: step() inside swap_meta_weights(); the model holds the meta "
                "weights there, and leaving the block puts the explored weights back"
            )

        handles = [self.register_step_pre_hook(refuse), self.inner.register_step_pre_hook(refuse),
                   self.register_meta_step_pre_hook(refuse)]
        try:
            yield
        finally:
            for handle in handles:
                handle.remove()
            with torch.no_grad():
                copy_(explored, saved, foreach)

    @overload
    def step(self, closure: None = None) -> None: ...

    @overload
    def step(self, closure: Callable[[], float]) -> float: ...

    def step(self, closure: Callable[[], float] | None = None) -> float | None:
        """One inner step; after every ``inner_steps``-th one, the meta step too.

        With a closure, the losses it returns are checked (without a host sync) at the meta step.
        """
        self._adopt_new_groups()
        if self._scaler_skipped():  # not an inner step: the batch is lost, as in plain AMP training
            return None
        if not self._begun:
            self._begin_iteration()
        loss = self._inner_step(closure)
        self._note_loss(loss)
        if self._count_inner_step():
            self.meta_step()
        return loss

    @torch.no_grad()
    def meta_step(self) -> None:
        """Meta step now: move the meta weights toward the model's, then reset the model to them.

        With no inner step since the last meta step there is nothing to meta-learn from: it
        does nothing and is not counted. Three phases: the targets θᴸ, their check, the update.
        """
        if self._steps_in_iteration == 0:
            return
        uniform = self._prepare_meta_step()
        for hook in list(self._meta_step_pre_hooks.values()):
            hook(self)
        explored_groups, meta_groups = self._trainable_groups()
        target_groups, losses_flag = self._targets(explored_groups, meta_groups)
        if self.check_finite:
            bad = self._check_targets(target_groups, losses_flag, uniform)
            if bad is not None:
                self._reject(explored_groups, meta_groups, bad, uniform)
                return
        self._apply(explored_groups, meta_groups, target_groups, uniform)

    # --- the meta step's phases -------------------------------------------------------------

    def _targets(self, explored_groups: list[list[Tensor]], meta_groups: list[list[Tensor]]
                 ) -> tuple[list[list[Tensor]], Tensor | None]:
        """θᴸ as the meta step reads it: the explored weights themselves, or, in local mode,
        their average over the process group (with the ranks' loss flags), and under master
        weights in the meta weights' fp32."""
        if self.process_group is None and not self.master_weights:
            return explored_groups, None  # the common case
        targets, flag = _flat(explored_groups), None
        if self.process_group is not None and targets:
            targets, flag = self._average_over_group(targets)
        if self.master_weights:
            targets = [t if t.dtype == m.dtype else t.to(m.dtype) for t, m in zip(targets, _flat(meta_groups),
                                                                                  strict=True)]
        return regroup(targets, explored_groups), flag

    def _check_targets(self, target_groups: list[list[Tensor]], losses_flag: Tensor | None,
                       uniform: bool) -> str | None:
        """What is not finite (a loss, θᴸ, a buffer), or None. The targets are the explored
        weights, overwritten afterwards, or fresh buffers: the in-place AMP check may run on them."""
        targets = _flat(target_groups)
        found = found_non_finite_(local_tensors(targets) if self._sharded else targets,
                                  uniform=uniform) if targets else None
        losses_bad = self._losses_bad() if losses_flag is None else bool(losses_flag)
        weights_bad = found is not None and bool(found)
        if self._sharded:  # each rank saw its shards only: all raise or skip together
            losses_bad, weights_bad = any_rank([losses_bad, weights_bad], targets)
        if losses_bad:
            return "a non-finite loss"
        if weights_bad:
            return "non-finite weights"
        if self.module is not None and not all_finite([b for b in self._buffers() if b.is_floating_point()]):
            return "non-finite buffers"
        return None

    def _apply(self, explored_groups: list[list[Tensor]], meta_groups: list[list[Tensor]],
               target_groups: list[list[Tensor]], uniform: bool) -> None:
        """The meta optimizer's step on θ_meta toward θᴸ, then the model put on the result."""
        written_check = self.check_finite and not isinstance(self.meta_optimizer, LerpSGD)
        before = [m.clone() for m in _flat(meta_groups)] if written_check else None
        apply_meta_step(self.meta_optimizer, meta_groups, target_groups)
        if before is not None and self._written_non_finite(meta_groups, before):
            self._reject(explored_groups, meta_groups, "non-finite meta weights written by the meta optimizer",
                         uniform)
            return
        explored, meta_flat = _flat(explored_groups), _flat(meta_groups)
        if self._sharded:  # FSDP2: the elementwise work runs on each rank's shards, no communication
            explored, meta_flat = local_tensors(explored), local_tensors(meta_flat)
        copy_(explored, meta_flat, self._foreach_for(uniform))
        self._end_meta_iteration(taken=True)
        for hook in list(self._meta_step_post_hooks.values()):
            hook(self)
        self._stepped()

    def _written_non_finite(self, meta_groups: list[list[Tensor]], before: list[Tensor]) -> bool:
        """After a meta optimizer other than LerpSGD: the meta weights it wrote are not all finite
        (Adam over fp16, where eps rounds to 0). Then they, and its state, are put back."""
        meta_flat = _flat(meta_groups)
        (bad,) = any_rank([not all_finite(local_tensors(meta_flat))], meta_flat)
        if bad:
            copy_(meta_flat, before, foreach=False)
            for index in poisoned_state(self.meta_optimizer, meta_flat):
                self.meta_optimizer.state.pop(meta_flat[index], None)
        return bool(bad)

    @eager
    def _reject(self, explored_groups: list[list[Tensor]], meta_groups: list[list[Tensor]], what: str,
                uniform: bool) -> None:
        """Put the model back on the meta weights, end the meta-iteration untaken, then skip or raise."""
        explored, meta_flat = _flat(explored_groups), _flat(meta_groups)
        if self._sharded:
            explored, meta_flat = local_tensors(explored), local_tensors(meta_flat)
        copy_(explored, meta_flat, self._foreach_for(uniform))
        self._end_meta_iteration(taken=False)
        reset = "was dropped (reset_inner_state)" if self.reset_inner_state else "holding non-finite values was reset"
        self._skip_or_raise(what, self.meta_step_count, "the meta weights are untouched, the model was put back "
                                                        f"on them and inner optimizer state {reset}")

    # --- internals ------------------------------------------------------------------------
    #
    # Bookkeeping runs eagerly under torch.compile (see _compile.py). The tensor work of the
    # meta step (the finiteness check, the lerp, the copies) is traced.

    @eager
    def _begin_iteration(self) -> None:
        """The meta-iteration starts from the parameters as they are now."""
        self._begin_update()
        self._follow_params()
        self._take_start()
        self._begun = True

    @torch.no_grad()
    def _take_start(self) -> None:
        """The meta weights := the parameters (under master weights, only where the parameter is no
        longer the fp32 meta weight rounded: a write from outside)."""
        params, meta_flat = self._params(), _flat(self._meta_groups)
        if self._sharded:
            params, meta_flat = local_tensors(params), local_tensors(meta_flat)
        if not self.master_weights:
            copy_(meta_flat, params, self._foreach_for(self._meta_layout is not None and self._meta_layout[0]
                                                       is not None))
            return
        for p, m in zip(params, meta_flat, strict=True):
            if p.dtype == m.dtype:
                m.copy_(p)
            else:
                m.copy_(torch.where(p == m.to(p.dtype), m, p.to(m.dtype)))

    @eager
    def _count_inner_step(self) -> bool:
        """Count the inner step; is the meta step due? A wrapped inner optimizer's step counts when
        it stepped (a GradientAccumulation's window)."""
        self.last_outcome = StepOutcome.ACCUMULATING
        inner = self.inner
        if isinstance(inner, WrappedOptimizer) and inner.last_outcome is not StepOutcome.STEPPED:
            return False
        self.inner_step_count += 1
        self._steps_in_iteration += 1
        return self._steps_in_iteration >= self.inner_steps

    @eager
    def _prepare_meta_step(self) -> bool:
        self._adopt_new_groups()
        return self._follow_params()

    @eager
    def _end_meta_iteration(self, taken: bool) -> None:
        self._end_iteration(taken)
        self._begun = False

    def _average_over_group(self, explored: list[Tensor]) -> tuple[list[Tensor], Tensor | None]:
        """Local mode: θᴸ averaged over the process group in one bucketed all-reduce.

        With the check on, each rank's "a loss was not finite" flag rides along (every rank
        sends one, so the buffers match), and every rank then raises or skips alike.
        """
        flag = None
        if self.check_finite:
            finite = self._losses_finite
            flag = torch.tensor([0.0 if finite is True else 1.0], device=explored[0].device) \
                if isinstance(finite, bool) else finite.logical_not().reshape(1).to(explored[0].device)
        return all_reduce_mean(explored, self.process_group, flag=flag)

    def _foreach_for(self, uniform: bool) -> bool:
        """``foreach``, or for None the rule of ``torch.nn.utils.clip_grad_norm_``: foreach
        kernels wherever the tensors (one device, native tensor types) take them, CPU included.

        torch.optim keeps CPU on the single-tensor path because its foreach steps allocate
        intermediates; the meta step's kernels (lerp_, copy_) work in place, and on CPU foreach
        saves a Python dispatch per tensor (docs/benchmarks.md).
        """
        if self.foreach is not None:
            return self.foreach
        return uniform and self._meta_layout is not None and self._meta_layout[1]

    def _adopt_group(self, index: int, group: dict[str, Any]) -> None:
        """A new group's meta weights, in a new group of the meta optimizer."""
        if sharded(group["params"]):
            if self.process_group is not None:
                raise ValueError(SHARDED_LOCAL_MODE)
            self._sharded = True
        weights = meta_copy(group["params"], self.master_weights)
        self._meta_groups.append(weights)
        self._meta_layout = None
        self.meta_optimizer.add_param_group({"params": weights})

    def _adopt_new_groups(self) -> None:
        super()._adopt_new_groups()
        groups = self.inner.param_groups
        if len(groups) == 1 and len(groups[0]["params"]) == len(self._meta_groups[0]):
            return  # the common case
        for i, (group, weights) in enumerate(zip(groups, self._meta_groups, strict=True)):
            if len(group["params"]) != len(weights):
                raise RuntimeError(
                    f"{type(self).__name__}: param group {i} now has {len(group['params'])} parameters "
                    f"but {len(weights)} meta weights; add parameters with add_param_group instead"
                )

    def _follow_params(self) -> bool:
        """Move meta weights (and their meta optimizer state) to their parameter's device/dtype.

        ``model.to(...)`` / ``model.double()`` change the parameters in place after this
        optimizer was built; like torch.optim state, the meta copies follow lazily. Returns
        whether the parameters share one device and dtype, and the meta weights too (fp32 for
        half-precision parameters under ``master_weights``, else the parameters'). The common
        case is one pass over the parameters: the meta weights' layout is cached, as only this
        class moves them.
        """
        params = self._params()
        key = common_device_and_dtype(params)
        if key is not None:
            key = (key[0], meta_dtype(key[1], self.master_weights))
            if self._meta_layout is None:
                self._meta_layout = layout(_flat(self._meta_groups))
            if key == self._meta_layout[0]:
                return True
        for i, (group, weights) in enumerate(zip(self.param_groups, self._meta_groups, strict=True)):
            for p, m in zip(group["params"], weights, strict=True):
                dtype = meta_dtype(p.dtype, self.master_weights)
                if m.device != p.device or m.dtype != dtype:
                    m.data = m.data.to(device=p.device, dtype=dtype)
                    self._follow_meta_state(m, self.meta_optimizer.param_groups[i])
        self._meta_layout = layout(_flat(self._meta_groups))  # now the parameters' layout
        return key is not None

    def _follow_meta_state(self, weight: Tensor, group: dict[str, Any]) -> None:
        # torch.optim's policy on load_state_dict: "step" stays where it is unless capturable
        # or fused; other floating state takes the parameter's dtype, all of it its device.
        state = self.meta_optimizer.state.get(weight, {})
        for key, value in state.items():
            if not isinstance(value, Tensor):
                continue
            if key == "step":
                if group.get("capturable") or group.get("fused"):
                    state[key] = value.to(device=weight.device)
            elif value.is_floating_point():
                state[key] = value.to(device=weight.device, dtype=weight.dtype)
            else:
                state[key] = value.to(device=weight.device)

    def _trainable_groups(self) -> tuple[list[list[Tensor]], list[list[Tensor]]]:
        """The explored weights and their meta weights, per group, without the frozen parameters
        (``requires_grad=False``): those sit out the meta step, and their meta weights follow them."""
        explored_groups, meta_groups = [], []
        for group, weights in zip(self.param_groups, self._meta_groups, strict=True):
            params = group["params"]
            if all(p.requires_grad for p in params):  # the common case: no list building
                explored_groups.append(params)
                meta_groups.append(weights)
                continue
            explored_groups.append([p for p in params if p.requires_grad])
            meta_groups.append([m for p, m in zip(params, weights, strict=True) if p.requires_grad])
        return explored_groups, meta_groups

    # --- state_dict ----------------------------------------------------------------------

    def _state(self) -> WrapperState:
        meta_weights = list(self.meta_parameters())  # between meta-iterations: the parameters' values
        meta, found = self._meta_state_dict()
        return WrapperState(
            header={**self._counters_header(), "meta_placeholders": found, "master_weights": self.master_weights,
                    "iteration_begun": self._begun},
            per_param=[{"meta_weight": m} for m in meta_weights],
            meta=meta,
        )

    def _check_state(self, own: WrapperState) -> None:
        owner, header = type(self).__name__, own.header
        self._follow_params()
        self._check_equal(header, "master_weights", self.master_weights)
        self._check_flag(header, "iteration_begun")
        self._check_counters(own, last=self.inner_steps - 1)
        saved = [entry.get("meta_weight") for entry in own.per_param]
        for src, dst in zip(saved, _flat(self._meta_groups), strict=True):
            if not isinstance(src, Tensor) or src.shape != dst.shape:
                shape = tuple(src.shape) if isinstance(src, Tensor) else type(src).__name__
                raise ValueError(f"Invalid {owner} state_dict: a meta_weight of shape {shape} does not match "
                                 f"{tuple(dst.shape)}")
            if src.dtype != dst.dtype and src.is_floating_point() and dst.is_floating_point() and \
                    torch.finfo(src.dtype).bits > torch.finfo(dst.dtype).bits:
                raise ValueError(f"Invalid {owner} state_dict: a meta_weight of dtype {src.dtype} would be rounded "
                                 f"to {dst.dtype}; build the optimizer with the settings it was saved with")
        if not all_finite(local_tensors([t for t in saved if t is not None])):
            raise ValueError(f"Invalid {owner} state_dict: meta_weight values are not all finite")

    def _load_state(self, own: WrapperState) -> None:
        self._load_counters(own)
        with torch.no_grad():
            for entry, dst in zip(own.per_param, _flat(self._meta_groups), strict=True):
                dst.copy_(entry["meta_weight"])
        self._begun = bool(own.header["iteration_begun"])

    def __repr__(self) -> str:
        return (
            f"ReptileOptimizer(inner={type(self.inner).__name__}, inner_steps={self.inner_steps}, "
            f"meta_optimizer={type(self.meta_optimizer).__name__}"
            f"(lr={self.meta_optimizer.param_groups[0]['lr']}), "
            f"reset_inner_state={self.reset_inner_state}, on_nonfinite={self.on_nonfinite!r})"
        )


def _flat(groups: list[list[Tensor]]) -> list[Tensor]:
    return groups[0] if len(groups) == 1 else [t for group in groups for t in group]
