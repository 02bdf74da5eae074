"""The meta step as a torch.optim optimizer: ``LerpSGD``, and ``apply_meta_step`` for any other.

Reptile's meta step is SGD with learning rate β on the pseudo-gradient θ_meta − θᴸ:

    θ_meta ← θ_meta − β (θ_meta − θᴸ) = lerp(θ_meta, θᴸ, β).

``LerpSGD`` computes it as that lerp, one ``torch._foreach_lerp_`` per param group, so it needs
no pseudo-gradient buffers, and β = 0 and β = 1 are exact (the identity and θᴸ). It is a real
``torch.optim.Optimizer``: ``step`` runs through torch's own step wrapper, so step hooks (the
optimizer's and the global ones), the profiler's ``Optimizer.step#LerpSGD.step`` range and LR
schedulers' bookkeeping all see it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any, overload

import torch
from torch import Tensor
from torch.optim import SGD, Optimizer

from ._checks import check_bool, check_rate
from ._tensors import local_tensors
from .functional import _multi_tensor_reptile_update, _single_tensor_reptile_update, default_foreach

__all__ = ["LerpSGD", "apply_meta_step", "is_plain_sgd"]

# The options of a torch.optim.SGD param group under which its step is the lerp (up to rounding).
_PLAIN_SGD = {"momentum": 0, "dampening": 0, "weight_decay": 0, "nesterov": False, "maximize": False}

Targets = Sequence[Sequence[Tensor | None]]


class LerpSGD(Optimizer):
    """SGD on the pseudo-gradient θ_meta − θᴸ, computed as a lerp toward θᴸ.

    ``step_toward(targets)`` moves each parameter toward its target (the explored weights θᴸ),
    one ``lerp_`` per tensor: θ ← θ + lr·(target − θ). This is ``torch.optim.SGD(lr=lr)`` given
    the gradient θ − target, up to rounding, with β = 1 landing exactly on θᴸ. It is
    ``ReptileOptimizer``'s and ``BatchedReptile``'s default meta optimizer, built as
    ``LerpSGD(meta_weights, lr=meta_lr)``; schedule β with any LR scheduler on it.

    Args:
        params: the meta weights θ_meta (tensors or param groups), updated in place.
        lr: β ≥ 0 (finite): 0 keeps θ_meta, 1 copies θᴸ.
        foreach: one ``torch._foreach_lerp_`` per group instead of a ``lerp_`` per tensor;
            ``None`` (default) uses it wherever the group's tensors (one device, native tensor
            types) take it, CPU included: see ``reptile_opt.functional.default_foreach``.
    """

    def __init__(self, params: Iterable[Tensor] | Iterable[dict[str, Any]], lr: float = 0.5, *,
                 foreach: bool | None = None) -> None:
        lr = check_rate("lr", lr)
        if foreach is not None:
            check_bool("foreach", foreach)
        # torch.optim adds "differentiable" to the defaults after the first groups are in: given
        # here, a group added later has the same keys as the first ones
        super().__init__(params, {"lr": lr, "foreach": foreach, "differentiable": False})
        self._targets: Targets | None = None

    def step_toward(self, targets: Targets) -> None:
        """Move every param group toward its targets: ``targets[i]`` matches group ``i``'s params.

        A ``None`` target leaves its parameter as it is (as a ``None`` gradient does in
        torch.optim). Every target must have its parameter's shape (a target that would
        broadcast is refused before any weight moves). It runs ``step()``, so step hooks, the
        profiler's range and LR schedulers see a step; the lr is read from the group when the
        step runs, so a step pre hook may still change it.
        """
        if len(targets) != len(self.param_groups):
            raise ValueError(f"LerpSGD.step_toward: {len(targets)} target lists for {len(self.param_groups)} "
                             "param groups")
        for i, (group, target) in enumerate(zip(self.param_groups, targets, strict=True)):
            params = group["params"]
            if len(target) != len(params):
                raise ValueError(f"LerpSGD.step_toward: {len(target)} targets for {len(params)} parameters")
            for j, (p, t) in enumerate(zip(params, target, strict=True)):
                if t is not None and t.shape != p.shape:  # lerp_ would broadcast it
                    raise ValueError(f"LerpSGD.step_toward: target {j} of param group {i} has shape "
                                     f"{tuple(t.shape)}, but its parameter's is {tuple(p.shape)}")
        self._targets = targets
        try:
            self.step()
        finally:
            self._targets = None

    @overload
    def step(self, closure: None = None) -> None: ...

    @overload
    def step(self, closure: Callable[[], float]) -> float: ...

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:
        """The lerp toward the targets ``step_toward`` gives; called on its own it has none and raises.

        A closure is evaluated first (torch.optim's contract) and its loss returned.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        if self._targets is None:
            raise RuntimeError("LerpSGD.step: no targets to move toward; call step_toward(targets)")
        for group, given in zip(self.param_groups, self._targets, strict=True):
            params: list[Tensor] = group["params"]
            if any(t is None for t in given):
                params = [p for p, t in zip(params, given, strict=True) if t is not None]
            target = [t for t in given if t is not None]
            if not params:
                continue
            params, target = local_tensors(params), local_tensors(target)  # DTensors: their shards
            foreach = group["foreach"]
            if foreach is None:
                foreach = default_foreach(params)
            update = _multi_tensor_reptile_update if foreach else _single_tensor_reptile_update
            update(params, target, float(group["lr"]))
        return loss


def is_plain_sgd(optimizer: Optimizer) -> bool:
    """True for a ``torch.optim.SGD`` whose step is the lerp up to rounding (no momentum and the like).

    Such an optimizer still steps on the pseudo-gradient (it needs ``.grad`` buffers); build
    ``LerpSGD`` instead for the buffer-free lerp.
    """
    if type(optimizer) is not SGD:
        return False
    return all(all(g[key] == plain for key, plain in _PLAIN_SGD.items()) for g in optimizer.param_groups)


@torch.no_grad()
def apply_meta_step(
    meta_optimizer: Optimizer,
    meta_groups: list[list[Tensor]],
    target_groups: list[list[Tensor]],
) -> None:
    """Step ``meta_optimizer`` (over ``meta_groups``) with the pseudo-gradient meta − target.

    A ``LerpSGD`` steps toward the targets directly. Any other optimizer gets
    ``.grad = meta − target`` on each meta tensor and really steps, and the gradients are freed
    afterwards. Either way the step is ``meta_optimizer.step``, with its hooks.
    """
    if isinstance(meta_optimizer, LerpSGD):
        meta_optimizer.step_toward([_aligned(group["params"], meta, target) for group, meta, target
                             in zip(meta_optimizer.param_groups, meta_groups, target_groups, strict=True)])
        return
    for meta, target in zip(meta_groups, target_groups, strict=True):
        for m, t in zip(meta, target, strict=True):
            m.grad = m - t
    meta_optimizer.step()
    for meta in meta_groups:
        for m in meta:
            m.grad = None


def _aligned(params: list[Tensor], meta: list[Tensor], target: list[Tensor]) -> Sequence[Tensor | None]:
    """``target`` in the order of the group's ``params``, None where ``meta`` leaves one out."""
    if len(meta) == len(params):  # the common case: every parameter steps
        return target
    by_id = {id(m): t for m, t in zip(meta, target, strict=True)}
    return [by_id.get(id(p)) for p in params]
