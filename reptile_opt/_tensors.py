"""Tensor-list helpers of ReptileOptimizer: layouts, meta-weight copies, poisoned state."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer
from torch.utils._foreach_utils import _has_foreach_support

from .functional import on_device

__all__ = ["Layout", "common_device_and_dtype", "copy_", "layout", "local_tensors",
           "meta_copy", "meta_dtype", "poisoned_state", "regroup", "sharded"]

_HALF_DTYPES = (torch.float16, torch.bfloat16)

# The (device, dtype) tensors share (None when mixed), and whether foreach kernels take them.
Layout = tuple[tuple[torch.device, torch.dtype] | None, bool]


def common_device_and_dtype(tensors: list[Tensor]) -> tuple[torch.device, torch.dtype] | None:
    """The (device, dtype) all ``tensors`` share, or None when they are mixed (or absent)."""
    if not tensors:
        return None
    dtype = tensors[0].dtype
    if not all(t.dtype == dtype for t in tensors):  # dtypes first: cheaper than devices
        return None
    device = tensors[0].device
    return (device, dtype) if on_device(tensors, device) else None


def sharded(tensors: Iterable[Tensor]) -> bool:
    """Whether any tensor is a DTensor (FSDP2's sharded parameters, tensor parallelism).

    Without a DTensor in the process, ``torch.distributed.tensor`` was never imported: then the
    answer is False at no cost, and reptile_opt never imports it itself.
    """
    module = sys.modules.get("torch.distributed.tensor")
    return module is not None and any(isinstance(t, module.DTensor) for t in tensors)


def local_tensors(tensors: list[Tensor]) -> list[Tensor]:
    """Each DTensor's local shard (a view: writing it writes the DTensor), other tensors as they are.

    The meta step's elementwise work (lerp, copy, the finiteness check) runs on the shards: the
    meta weights are sharded as their parameters, so no communication is needed.
    """
    module = sys.modules.get("torch.distributed.tensor")
    if module is None:
        return tensors
    return [t.to_local() if isinstance(t, module.DTensor) else t for t in tensors]


def layout(tensors: list[Tensor]) -> Layout:
    key = common_device_and_dtype(tensors)
    return key, key is not None and _has_foreach_support(tensors, key[0])


def regroup(flat: list[Tensor], groups: list[list[Tensor]]) -> list[list[Tensor]]:
    """``flat`` cut into lists of the sizes of ``groups``."""
    out, start = [], 0
    for group in groups:
        out.append(flat[start:start + len(group)])
        start += len(group)
    return out


def meta_dtype(dtype: torch.dtype, master_weights: bool) -> torch.dtype:
    """The meta weights' dtype for a parameter's: fp32 for fp16/bf16 under master weights."""
    return torch.float32 if master_weights and dtype in _HALF_DTYPES else dtype


def meta_copy(params: Iterable[Tensor], master_weights: bool = False) -> list[Tensor]:
    return [p.detach().to(meta_dtype(p.dtype, master_weights), copy=True,
                          memory_format=torch.preserve_format) for p in params]


def copy_(dst: list[Tensor], src: list[Tensor], foreach: bool) -> None:
    if not dst:
        return
    if foreach:
        torch._foreach_copy_(dst, src)
    else:
        for d, s in zip(dst, src, strict=True):
            d.copy_(s)


def _holds_non_finite(value: Any) -> bool:
    if isinstance(value, Tensor):
        return value.is_floating_point() and not bool(value.isfinite().all())
    if isinstance(value, (list, tuple)):
        return any(_holds_non_finite(v) for v in value)
    if isinstance(value, dict):
        return any(_holds_non_finite(v) for v in value.values())
    return False


def poisoned_state(optimizer: Optimizer, params: list[Tensor]) -> list[int]:
    """The indices (in ``params``) whose optimizer state holds NaN/inf, those values set to 0 in place.

    The entries stay, with their structure, until the next step drops them: a state_dict taken
    in between keeps the same keys (what torch.distributed.checkpoint's templates need)."""
    poisoned = []
    for index, param in enumerate(params):
        state = optimizer.state.get(param)
        if state and _holds_non_finite(state):
            for value in state.values():
                if isinstance(value, Tensor) and value.is_floating_point():
                    value.nan_to_num_(0.0, 0.0, 0.0)
            poisoned.append(index)
    return poisoned
