"""Functional form of the Reptile meta update, on lists of tensors:

    θ_meta ← θ_meta + β (θᴸ − θ_meta),

computed as ``lerp`` so that β = 0 and β = 1 are exact (the identity and θᴸ). The single-tensor
path is the reference; the foreach path is tested equal to it bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.utils._foreach_utils import _has_foreach_support

from ._checks import check_rate

__all__ = ["reptile_update", "all_finite", "default_foreach", "found_non_finite_"]

# The dtypes torch._amp_foreach_non_finite_check_and_unscale_ takes (complex ones it does not).
_AMP_CHECK_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def reptile_update(
    meta_params: Sequence[Tensor],
    explored_params: Sequence[Tensor],
    meta_lr: float,
    *,
    foreach: bool | None = None,
) -> None:
    """Move ``meta_params`` in place toward ``explored_params`` by ``meta_lr``.

    Args:
        meta_params: the meta weights θ_meta, updated in place.
        explored_params: the explored weights θᴸ reached by the inner loop (read only).
        meta_lr: β ≥ 0. β = 1 copies θᴸ, β = 0 leaves θ_meta unchanged.
        foreach: use the multi-tensor kernel; ``None`` (default) uses it wherever the tensors
            (on one device, native tensor types) take it, CPU included: see
            [`default_foreach`][reptile_opt.functional.default_foreach].
    """
    meta_lr = check_rate("meta_lr", meta_lr)
    if len(meta_params) != len(explored_params):
        raise ValueError(
            f"meta_params and explored_params differ in length: "
            f"{len(meta_params)} != {len(explored_params)}"
        )
    for m, e in zip(meta_params, explored_params, strict=True):
        if m.shape != e.shape:
            raise ValueError(f"Shape mismatch in reptile_update: {tuple(m.shape)} vs {tuple(e.shape)}")
    if not meta_params:
        return
    if foreach is None:
        foreach = default_foreach(list(meta_params))
    if foreach:
        _multi_tensor_reptile_update(list(meta_params), list(explored_params), meta_lr)
    else:
        _single_tensor_reptile_update(meta_params, explored_params, meta_lr)


def default_foreach(tensors: Sequence[Tensor]) -> bool:
    """What ``foreach=None`` means here: the rule of ``torch.nn.utils.clip_grad_norm_``.

    Foreach kernels whenever the tensors sit on one device that has them (CUDA, XPU, ..., and
    CPU) and are native tensors (no subclasses). torch.optim's steps keep CPU on the
    single-tensor path because their foreach forms allocate intermediates; the Reptile update
    is one in-place ``lerp_`` (and the meta step's copy one ``copy_``), so on CPU foreach costs
    no memory and saves a Python dispatch per tensor (docs/benchmarks.md).
    """
    if not tensors:
        return False
    tensors = list(tensors)
    device = tensors[0].device
    return _has_foreach_support(tensors, device) and on_device(tensors, device)


def on_device(tensors: Sequence[Tensor], device: torch.device) -> bool:
    """True when every tensor is on ``device`` (CPU checked without building device objects)."""
    if device.type == "cpu":
        return all(t.is_cpu for t in tensors)
    return all(t.device == device for t in tensors)


def _single_tensor_reptile_update(
    meta_params: Sequence[Tensor], explored_params: Sequence[Tensor], meta_lr: float
) -> None:
    with torch.no_grad():
        for meta, explored in zip(meta_params, explored_params, strict=True):
            meta.lerp_(explored, meta_lr)


def _multi_tensor_reptile_update(
    meta_params: list[Tensor], explored_params: list[Tensor], meta_lr: float
) -> None:
    with torch.no_grad():
        torch._foreach_lerp_(meta_params, explored_params, meta_lr)


def all_finite(tensors: Sequence[Tensor]) -> bool:
    """True when every element of every tensor is finite; the tensors are only read.

    One fused multi-tensor norm (a single kernel on CUDA) and one host sync. A norm can
    overflow for large finite values, so a non-finite norm is confirmed tensor by tensor.
    The meta step uses the faster [`found_non_finite_`][reptile_opt.functional.found_non_finite_]
    on the weights it is about to overwrite anyway.
    """
    if not tensors:
        return True
    with torch.no_grad():
        norms = torch._foreach_norm(list(tensors))
        try:
            if bool(torch.stack(norms).isfinite().all()):
                return True
        except RuntimeError:  # tensors on several devices: no single stack
            pass
        return all(bool(t.isfinite().all()) for t in tensors)


@torch.no_grad()
def found_non_finite_(tensors: Sequence[Tensor], *, uniform: bool = False) -> Tensor:
    """A one-element float32 tensor on ``tensors[0]``'s device: 0 when every element is finite.

    No host sync: ``bool(found_non_finite_(ts))`` is the one sync. It is torch's AMP unscale
    kernel, ``torch._amp_foreach_non_finite_check_and_unscale_``, with scale 1: GradScaler's
    inf check, one multi-tensor pass. That kernel rewrites each element with itself, so the
    values are unchanged (bit for bit, subnormals and signed zeros included) but the tensors
    must be writable and their version counters advance, as after any in-place op; hence
    the trailing underscore.

    ``uniform=True`` promises that all tensors share one device and dtype and skips the
    grouping. Otherwise, and whenever the single call is refused, the tensors are checked in
    (device, dtype) groups, one kernel call each, and a group the kernel does not take
    (complex dtypes, memory-overlapping views) tensor by tensor with ``isfinite``; the
    per-device flags are summed on the first device.
    """
    if not tensors:
        raise ValueError("found_non_finite_: expected at least one tensor")
    tensors = list(tensors)
    device = tensors[0].device
    if uniform and tensors[0].dtype in _AMP_CHECK_DTYPES:
        found = torch.zeros(1, device=device)
        try:
            torch._amp_foreach_non_finite_check_and_unscale_(tensors, found, torch.ones(1, device=device))
            return found
        except RuntimeError:  # e.g. an expanded (memory-overlapping) tensor: the groups below
            pass
    groups: dict[tuple[torch.device, torch.dtype], list[Tensor]] = {}
    for t in tensors:
        groups.setdefault((t.device, t.dtype), []).append(t)
    flags = [_group_found_non_finite_(group, dev, dtype) for (dev, dtype), group in groups.items()]
    found = flags[0].to(device)
    for flag in flags[1:]:
        found += flag.to(device)
    return found


def _group_found_non_finite_(group: list[Tensor], device: torch.device, dtype: torch.dtype) -> Tensor:
    found = torch.zeros(1, device=device)
    if dtype in _AMP_CHECK_DTYPES:
        try:
            torch._amp_foreach_non_finite_check_and_unscale_(group, found, torch.ones(1, device=device))
            return found
        except RuntimeError:  # a tensor it cannot write; what it did check is unchanged
            found.zero_()
    for t in group:
        found += t.isfinite().logical_not().any()
    return found
