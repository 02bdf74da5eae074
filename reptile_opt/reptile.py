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
    check_bool,
    check_built_meta_optimizer,
    check_count,
    check_meta_optimizer_factory,
    check_rate,
)
from ._compile import eager
from ._tensors import (
    Layout,
    common_device_and_dtype,
    copy_,
    layout,
    local_tensors,
    meta_copy,
    meta_dtype,
    regroup,
    sharded,
)
from ._wrapper import (
    StepOutcome,
    WrappedOptimizer,
    WrapperState,
    check_inner,
    check_saved_count,
    materialize_state,
    wrapped_chain,
)
from .distributed import all_reduce_mean, any_rank, check_process_group
from .functional import all_finite, default_foreach, found_non_finite_
from .lerp_sgd import LerpSGD, apply_meta_step, is_plain_sgd

__all__ = ["ReptileOptimizer", "apply_meta_step", "is_plain_sgd"]

MetaOptimizerFactory = Callable[[list[dict[str, Any]]], Optimizer]
MetaStepHook = Callable[["ReptileOptimizer"], None]
SHARDED_LOCAL_MODE = (
    "Invalid process_group: local mode over sharded (FSDP2 / DTensor) parameters is not supported: under "
    "FSDP2 every inner step already reduce-scatters the gradients over the shard group, so there is "
    "no local exploration to average; use process_group=None (synced mode), or DDP with local mode"
)


class ReptileOptimizer(WrappedOptimizer):
    """Reptile (Nichol et al. 2018) over any inner optimizer; Lookahead is a special case.

    Args:
        inner: the optimizer of the inner loop (any ``torch.optim.Optimizer`` but another
            ``ReptileOptimizer``). Its ``param_groups`` are shared, so schedulers on this
            optimizer schedule α.
        inner_steps: L, the inner steps per meta-iteration (an int ≥ 1).
        meta_lr: β ≥ 0 (finite), the lr of the default meta optimizer ``LerpSGD(lr=meta_lr)``.
            The default 0.5 is the paper's β (timm's Lookahead defaults to 0.5 too). β = 1 with
            ``reset_inner_state=False`` lands on θᴸ at every meta step, which makes the run the
            inner optimizer's own trajectory (plain training, not Reptile); β = 0 never moves.
        meta_optimizer: a factory ``params -> Optimizer`` for the meta step, called with one
            param group of meta weights per inner param group, e.g.
            ``functools.partial(torch.optim.Adam, lr=1e-3)``; it steps on the pseudo-gradient
            θ_meta − θᴸ, set as ``.grad``. Default: ``LerpSGD(lr=meta_lr)``, the same SGD step
            computed as a lerp without gradient buffers.
        reset_inner_state: clear the inner optimizer's state (momenta, Adam moments) after
            every meta step, so each meta-iteration starts the inner optimizer afresh.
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
        process_group: ``None`` (default, "synced" mode) leaves communication to the loop:
            under DDP the inner gradients are averaged at every inner step and the ranks stay
            identical. A ``torch.distributed`` ProcessGroup (or ``dist.group.WORLD``) is
            "local" mode, the local-SGD / DiLoCo scheme: each rank explores its own tasks with
            no communication (a plain model, or DDP under ``no_sync()``), and at the meta step
            θᴸ is averaged over the group in one bucketed all-reduce per (device, dtype)
            before the meta update, so every rank takes the same meta step. The non-finite
            check runs on the average, and the closure-loss flags are combined over the
            group in the same all-reduce, so all ranks raise or skip together. Inner
            optimizer state and buffers stay per rank.
        module: the model being trained. Its buffers (BatchNorm running statistics) are saved
            at the start of each meta-iteration, checked for non-finite values at the meta
            step, and put back when a meta-iteration is skipped or raises: a NaN batch's forward
            pass has written them before ``step()`` could see its loss. Without it, buffers are
            not checked or restored.

    ``last_outcome`` says what the last ``step()`` did: ``StepOutcome.ACCUMULATING`` (an inner
    step), ``STEPPED`` (the meta step was taken) or ``SKIPPED``. The wrapper contract
    (param groups, the non-finite policy, the versioned state_dict) is ``WrappedOptimizer``'s.

    Call ``step()`` once per inner step; every ``inner_steps``-th call also does the meta step.
    Buffers (BatchNorm running statistics) are not meta-learned: they follow the inner
    trajectory. Parameters with ``requires_grad=False`` sit out the meta step: they are neither
    interpolated nor reset, and their meta copy follows them.
    """

    STATE_KEYS = ("meta_optimizer_type", "inner_steps", "inner_step_count", "meta_step_count", "steps_in_iteration",
                  "losses_finite", "meta_fresh")
    UPDATE = "meta step"

    def __init__(
        self,
        inner: Optimizer,
        inner_steps: int,
        meta_lr: float = 0.5,
        *,
        meta_optimizer: MetaOptimizerFactory | None = None,
        reset_inner_state: bool = False,
        foreach: bool | None = None,
        on_nonfinite: str = "raise",
        check_finite: bool = True,
        max_consecutive_skips: int = 10,
        process_group: ProcessGroup | None = None,
        master_weights: bool = False,
        module: nn.Module | None = None,
    ) -> None:
        check_inner(inner)
        if any(isinstance(o, ReptileOptimizer) for o in wrapped_chain(inner)):
            raise TypeError(
                "Invalid inner optimizer: a ReptileOptimizer cannot be nested in another; wrap "
                "the plain inner optimizer once (one meta step per inner_steps inner steps)"
            )
        inner_steps = check_count("inner_steps", inner_steps)
        meta_lr = check_rate("meta_lr", meta_lr)
        check_meta_optimizer_factory(meta_optimizer)
        check_bool("reset_inner_state", reset_inner_state)
        if foreach is not None:
            check_bool("foreach", foreach)
        check_bool("master_weights", master_weights)
        if process_group is not None:
            check_process_group(process_group)
        is_sharded = sharded(p for group in inner.param_groups for p in group["params"])
        if is_sharded and process_group is not None:
            raise ValueError(SHARDED_LOCAL_MODE)
        super().__init__(inner, on_nonfinite=on_nonfinite, check_finite=check_finite,
                         max_consecutive_skips=max_consecutive_skips, module=module)

        meta_groups = [meta_copy(group["params"], master_weights) for group in inner.param_groups]
        meta_param_groups = [{"params": weights} for weights in meta_groups]
        if meta_optimizer is None:
            # foreach=None is decided once, on the meta weights as built, so the lerp does not
            # scan the tensors at every meta step (model.to() moves them all alike).
            lerp_foreach = default_foreach([m for g in meta_groups for m in g]) if foreach is None else foreach
            meta: Optimizer = LerpSGD(meta_param_groups, lr=meta_lr, foreach=lerp_foreach)
        else:
            meta = check_built_meta_optimizer(meta_optimizer(meta_param_groups), meta_param_groups)

        self.inner_steps = inner_steps
        self.reset_inner_state = reset_inner_state
        self.foreach = foreach
        self.process_group = process_group
        self.master_weights = master_weights
        self.meta_optimizer = meta
        self._meta_fresh = False  # placeholder meta optimizer state (materialize_state), dropped at the meta step
        self._meta_groups = meta_groups
        self._sharded = is_sharded  # DTensor parameters (FSDP2): the meta step works on local shards
        # The meta weights' layout, or None until _follow_params next looks (only this class
        # moves them).
        self._meta_layout: Layout | None = None
        self.inner_step_count = 0
        self.meta_step_count = 0
        self._steps_in_iteration = 0
        self._losses_finite: Tensor | None = None  # running AND over this iteration's losses
        self._meta_step_pre_hooks: OrderedDict[int, MetaStepHook] = OrderedDict()
        self._meta_step_post_hooks: OrderedDict[int, MetaStepHook] = OrderedDict()

    def meta_parameters(self) -> Iterator[Tensor]:
        """The meta weights θ_meta, in the order of the inner optimizer's parameters."""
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

    @contextlib.contextmanager
    def swap_meta_weights(self) -> Iterator[None]:
        """Put the model on the meta weights θ_meta for the ``with`` block, then back, exactly.

        For evaluating (or saving) the meta weights in the middle of a meta-iteration without
        ending it: ``with opt.swap_meta_weights(): evaluate(model)``. On leaving the block,
        an exception included, the trainable parameters get their explored values back bit
        for bit, so training continues as if the block had not run. It costs one temporary
        copy of the trainable parameters. Buffers (BatchNorm running statistics) are not
        swapped: they are not meta-learned and stay as the inner trajectory left them, so
        the block sees them as they are and anything it changes in them stays changed (use
        ``model.eval()`` inside). Parameters with ``requires_grad=False`` keep their values.
        Stepping this optimizer (or its inner one) inside the block raises ``RuntimeError``.
        """
        with torch.no_grad():
            self._adopt_new_groups()
            self._follow_params()
            explored_groups, meta_groups, _, _ = self._split_frozen()
            explored = [p for group in explored_groups for p in group]
            meta_flat = [m for group in meta_groups for m in group]
            if self._sharded:
                explored, meta_flat = local_tensors(explored), local_tensors(meta_flat)
            saved = [p.detach().clone(memory_format=torch.preserve_format) for p in explored]
            foreach = self.foreach is not False  # _foreach_copy_ takes mixed devices and dtypes too
            copy_(explored, meta_flat, foreach)

        def refuse(*_: Any) -> None:
            raise RuntimeError(
                "ReptileOptimizer: step() inside swap_meta_weights(); the model holds the meta "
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
        self._adopt_new_groups_eagerly()
        loss = self.inner.step(closure)
        finite = loss.detach().isfinite().all() if self.check_finite and isinstance(loss, Tensor) else None
        if self._count_inner_step(finite):
            self.meta_step()
        return loss

    @torch.no_grad()
    def meta_step(self) -> None:
        """Meta step now: move the meta weights toward the model's, then reset the model to them.

        With no inner step since the last meta step there is nothing to meta-learn from: it
        does nothing and is not counted.
        """
        if self._steps_in_iteration == 0:
            return
        uniform = self._prepare_meta_step()
        for hook in list(self._meta_step_pre_hooks.values()):
            hook(self)
        explored_groups, meta_groups, frozen_explored, frozen_meta = self._split_frozen()
        explored = [p for group in explored_groups for p in group]
        meta_flat = [m for group in meta_groups for m in group]
        foreach = self._foreach_for(uniform)
        if self._sharded:  # FSDP2: the elementwise work runs on each rank's shards, no communication
            explored_local, meta_local = local_tensors(explored), local_tensors(meta_flat)
        else:
            explored_local, meta_local = explored, meta_flat
        targets, target_groups, losses_flag = explored, explored_groups, None
        if self.process_group is not None and explored:
            targets, losses_flag = self._average_over_group(explored)
            target_groups = regroup(targets, explored_groups)
        if self.master_weights and explored and not (uniform and explored[0].dtype == meta_flat[0].dtype):
            # θᴸ in the meta weights' fp32, so the pseudo-gradient and the lerp are fp32 too
            targets = [t if t.dtype == m.dtype else t.to(m.dtype) for t, m in zip(targets, meta_flat, strict=True)]
            target_groups = regroup(targets, explored_groups)
        if self.check_finite:
            # The targets are the explored weights, overwritten below, or fresh buffers: the
            # in-place AMP check may run on them.
            found = found_non_finite_(local_tensors(targets) if self._sharded else targets,
                                      uniform=uniform) if targets else None
            if losses_flag is None:
                losses_bad = self._losses_finite is not None and not bool(self._losses_finite)
            else:
                losses_bad = bool(losses_flag)
            weights_bad = found is not None and bool(found)
            if self._sharded:  # each rank saw its shards only: all raise or skip together
                losses_bad, weights_bad = any_rank([losses_bad, weights_bad], explored)
            if losses_bad:
                self._non_finite(explored_local, meta_local, foreach, "a non-finite loss")
                return
            if weights_bad:
                self._non_finite(explored_local, meta_local, foreach, "non-finite weights")
                return
            if self.module is not None and not self._buffers_finite():
                self._non_finite(explored_local, meta_local, foreach, "non-finite buffers")
                return

        if self._meta_fresh:  # the placeholder state materialize_state gave it: the first meta step starts afresh
            self.meta_optimizer.state.clear()
            self._meta_fresh = False
        apply_meta_step(self.meta_optimizer, meta_groups, target_groups)
        copy_(explored_local, meta_local, foreach)
        if frozen_meta:
            copy_(local_tensors(frozen_meta), local_tensors(frozen_explored), foreach)
        self._count_meta_step()
        for hook in list(self._meta_step_post_hooks.values()):
            hook(self)
        self._stepped()  # after the hooks: what they leave in the buffers is the next iteration's start

    # --- internals ------------------------------------------------------------------------
    #
    # Bookkeeping runs eagerly under torch.compile (see _compile.py). The tensor work of the
    # meta step (the finiteness check, the lerp, the copies) is traced.

    @eager
    def _adopt_new_groups_eagerly(self) -> None:
        self._adopt_new_groups()
        self._before_inner_step()

    @eager
    def _count_inner_step(self, loss_finite: Tensor | None) -> bool:
        """Count the inner step (and AND its loss's finiteness in); is the meta step due?"""
        self.inner_step_count += 1
        self._steps_in_iteration += 1
        self.last_outcome = StepOutcome.ACCUMULATING
        self._after_inner_step()
        if loss_finite is not None:
            self._losses_finite = loss_finite if self._losses_finite is None else self._losses_finite & loss_finite
        return self._steps_in_iteration >= self.inner_steps

    @eager
    def _prepare_meta_step(self) -> bool:
        self._adopt_new_groups()
        return self._follow_params()

    @eager
    def _count_meta_step(self) -> None:
        self.meta_step_count += 1
        self._end_iteration()
        if self.reset_inner_state:
            self.inner.state.clear()

    def _average_over_group(self, explored: list[Tensor]) -> tuple[list[Tensor], Tensor | None]:
        """Local mode: θᴸ averaged over the process group in one bucketed all-reduce.

        With the check on, each rank's "a loss was not finite" flag rides along (every rank
        sends one, so the buffers match), and every rank then raises or skips alike.
        """
        flag = None
        if self.check_finite:
            flag = (torch.zeros(1, device=explored[0].device) if self._losses_finite is None
                    else self._losses_finite.logical_not())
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
        for i, (group, weights) in enumerate(zip(self.inner.param_groups, self._meta_groups, strict=True)):
            if len(group["params"]) != len(weights):
                raise RuntimeError(
                    f"ReptileOptimizer: param group {i} now has {len(group['params'])} parameters "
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
        groups = self.param_groups
        params = groups[0]["params"] if len(groups) == 1 else [p for g in groups for p in g["params"]]
        key = common_device_and_dtype(params)
        if key is not None:
            key = (key[0], meta_dtype(key[1], self.master_weights))
            if self._meta_layout is None:
                self._meta_layout = layout(list(self.meta_parameters()))
            if key == self._meta_layout[0]:
                return True
        for i, (group, weights) in enumerate(zip(self.param_groups, self._meta_groups, strict=True)):
            for p, m in zip(group["params"], weights, strict=True):
                dtype = meta_dtype(p.dtype, self.master_weights)
                if m.device != p.device or m.dtype != dtype:
                    m.data = m.data.to(device=p.device, dtype=dtype)
                    self._follow_meta_state(m, self.meta_optimizer.param_groups[i])
        self._meta_layout = layout(list(self.meta_parameters()))  # now the parameters' layout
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

    def _split_frozen(self) -> tuple[list[list[Tensor]], list[list[Tensor]], list[Tensor], list[Tensor]]:
        explored_groups, meta_groups, frozen_explored, frozen_meta = [], [], [], []
        for group, weights in zip(self.param_groups, self._meta_groups, strict=True):
            params = group["params"]
            if all(p.requires_grad for p in params):  # the common case: no list building
                explored_groups.append(params)
                meta_groups.append(weights)
                continue
            explored_groups.append([p for p in params if p.requires_grad])
            meta_groups.append([m for p, m in zip(params, weights, strict=True) if p.requires_grad])
            frozen_explored += [p for p in params if not p.requires_grad]
            frozen_meta += [m for p, m in zip(params, weights, strict=True) if not p.requires_grad]
        return explored_groups, meta_groups, frozen_explored, frozen_meta

    def _end_iteration(self) -> None:
        self._steps_in_iteration = 0
        self._losses_finite = None

    @eager
    def _non_finite(self, explored: list[Tensor], meta: list[Tensor], foreach: bool, what: str) -> None:
        """Put the model back on the meta weights, drop poisoned inner state, then skip or raise."""
        copy_(explored, meta, foreach)
        self._end_iteration()
        self._drop_poisoned_inner_state()
        self._skip_or_raise(what, self.meta_step_count,
                            "the meta weights are untouched, the model was put back on them and inner "
                            "optimizer state holding non-finite values was reset")

    # --- state_dict ----------------------------------------------------------------------

    def _materialize(self) -> None:
        super()._materialize()
        if not isinstance(self.meta_optimizer, LerpSGD) and materialize_state(self.meta_optimizer):
            self._meta_fresh = True

    def _state(self) -> WrapperState:
        self._follow_params()
        flag = None if self._losses_finite is None else bool(self._losses_finite)
        return WrapperState(
            header={"meta_optimizer_type": type(self.meta_optimizer).__qualname__,
                    "inner_steps": self.inner_steps, "inner_step_count": self.inner_step_count,
                    "meta_step_count": self.meta_step_count, "steps_in_iteration": self._steps_in_iteration,
                    "losses_finite": flag, "meta_fresh": self._meta_fresh},
            per_param=[{"meta_weight": m} for m in self.meta_parameters()],
            meta=self.meta_optimizer.state_dict(),
        )

    def _check_state(self, own: WrapperState) -> None:
        owner, header = "ReptileOptimizer", own.header
        self._follow_params()
        self._check_equal(header, "inner_steps", self.inner_steps)
        counts = {key: check_saved_count(header, key, owner)
                  for key in ("inner_step_count", "meta_step_count", "steps_in_iteration")}
        if counts["steps_in_iteration"] >= self.inner_steps:
            raise ValueError(f"Invalid {owner} state_dict: steps_in_iteration {counts['steps_in_iteration']} "
                             f"must be below inner_steps {self.inner_steps}")
        if counts["steps_in_iteration"] > counts["inner_step_count"]:
            raise ValueError(f"Invalid {owner} state_dict: steps_in_iteration {counts['steps_in_iteration']} "
                             f"exceeds inner_step_count {counts['inner_step_count']}")
        self._check_flag(header, "losses_finite", optional=True)
        self._check_flag(header, "meta_fresh")
        self._check_meta(own, self.meta_optimizer)
        saved = [entry.get("meta_weight") for entry in own.per_param]
        for src, dst in zip(saved, self.meta_parameters(), strict=True):
            if not isinstance(src, Tensor) or src.shape != dst.shape:
                shape = tuple(src.shape) if isinstance(src, Tensor) else type(src).__name__
                raise ValueError(f"Invalid {owner} state_dict: a meta_weight of shape {shape} does not match "
                                 f"{tuple(dst.shape)}")
        if not all_finite(local_tensors([t for t in saved if t is not None])):
            raise ValueError(f"Invalid {owner} state_dict: meta_weight values are not all finite")

    def _load_state(self, own: WrapperState) -> None:
        assert own.meta is not None  # _check_state refused a state without it
        self.meta_optimizer.load_state_dict(own.meta)
        with torch.no_grad():
            for entry, dst in zip(own.per_param, self.meta_parameters(), strict=True):
                dst.copy_(entry["meta_weight"])
        header = own.header
        self.inner_step_count = int(header["inner_step_count"])
        self.meta_step_count = int(header["meta_step_count"])
        self._steps_in_iteration = int(header["steps_in_iteration"])
        flag = header["losses_finite"]
        self._losses_finite = None if flag is None else torch.tensor(flag)
        self._meta_fresh = header["meta_fresh"]

    def __repr__(self) -> str:
        return (
            f"ReptileOptimizer(inner={type(self.inner).__name__}, inner_steps={self.inner_steps}, "
            f"meta_optimizer={type(self.meta_optimizer).__name__}"
            f"(lr={self.meta_optimizer.param_groups[0]['lr']}), "
            f"reset_inner_state={self.reset_inner_state}, on_nonfinite={self.on_nonfinite!r})"
        )
