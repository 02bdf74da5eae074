"""Communication for ReptileOptimizer's local mode: θᴸ averaged over a process group.

Local mode is the local-SGD family (Stich 2019, "Local SGD converges fast and communicates
little"; Lin et al. 2020, "Don't use large mini-batches, use local SGD"), and with an outer
Nesterov optimizer DiLoCo (Douillard et al. 2023): each rank takes its L inner steps on its own
tasks without communicating, then the explored weights are averaged over the R ranks,

    θ̄ᴸ = (1/R) Σ_r θᴸ_r,

and every rank takes the same meta step toward θ̄ᴸ. One all-reduce per
meta-iteration instead of DDP's one per inner step: L× fewer, of the same size.
"""

from __future__ import annotations

import enum
import sys
from collections.abc import Sequence
from typing import Final

import torch
import torch.distributed as dist
from torch import Tensor
from torch._utils import _flatten_dense_tensors, _unflatten_dense_tensors

__all__ = ["SYNCED", "Synced", "all_reduce_mean", "any_rank", "check_process_group"]


class Synced(enum.Enum):
    """The type of ``SYNCED``, ``process_group``'s default."""

    SYNCED = "synced"

    def __repr__(self) -> str:
        return "SYNCED"


SYNCED: Final = Synced.SYNCED
"""``process_group``'s default, synced mode: communication is left to the loop (DDP).

A default of its own rather than None because ``torch.distributed.group.WORLD`` is None until
``init_process_group`` has run: a ``process_group=dist.group.WORLD`` given too early must not
read as the default.
"""


def check_process_group(process_group: object) -> dist.ProcessGroup | None:
    """``process_group`` as the wrapper keeps it: None for synced mode, else the group.

    ``SYNCED`` (the default) is None; a ``torch.distributed`` ProcessGroup is itself. None is
    accepted once ``init_process_group`` has run (synced mode) and refused before, where it is
    what ``dist.group.WORLD`` is: local mode would silently be off.

    Raises:
        ValueError: None before ``init_process_group``.
        TypeError: anything else.
    """
    if process_group is SYNCED:
        return None
    if not dist.is_available():
        raise RuntimeError("Invalid process_group: torch.distributed is not available in this build")
    if process_group is None:
        if dist.is_initialized():
            return None
        raise ValueError(
            "Invalid process_group: None, which is what torch.distributed.group.WORLD is before "
            "init_process_group has run, so local mode would silently be off: call "
            "torch.distributed.init_process_group first, or leave process_group out for synced mode"
        )
    if not isinstance(process_group, dist.ProcessGroup):
        raise TypeError(
            f"Invalid process_group: {process_group!r} (expected a torch.distributed ProcessGroup, "
            "e.g. torch.distributed.group.WORLD once init_process_group has run, or leave it out "
            "for synced mode)"
        )
    return process_group


@torch.no_grad()
def any_rank(flags: Sequence[bool | Tensor], tensors: Sequence[Tensor]) -> list[bool]:
    """``flags`` OR-ed over every rank of the tensors' DTensor mesh (their values as they are,
    without communication, when none of the tensors is a DTensor).

    Each rank of a sharded model checks only its own shards, so "a value was not finite" must
    be agreed before the ranks raise or skip together: one all-reduce of ``len(flags)`` numbers
    per mesh dimension.
    """
    module = sys.modules.get("torch.distributed.tensor")
    dtensor = None if module is None else next((t for t in tensors if isinstance(t, module.DTensor)), None)
    if dtensor is None:
        return [bool(f) for f in flags]
    mesh, device = dtensor.device_mesh, dtensor.to_local().device
    agreed = torch.stack([torch.as_tensor(f, dtype=torch.float32, device=device).reshape(()) for f in flags])
    for dim in range(mesh.ndim):
        dist.all_reduce(agreed, op=dist.ReduceOp.MAX, group=mesh.get_group(dim))
    return [bool(v) for v in agreed.tolist()]


@torch.no_grad()
def all_reduce_mean(
    tensors: Sequence[Tensor], process_group: dist.ProcessGroup | None, *, flag: Tensor | None = None
) -> tuple[list[Tensor], Tensor | None]:
    """The mean of ``tensors`` over the group, as views into one flat buffer per (device, dtype).

    The inputs are read, not written. Each (device, dtype) bucket is flattened
    (``torch._utils._flatten_dense_tensors``, one copy), summed with a single
    ``dist.all_reduce`` and divided by the group size; a model of one dtype on one device is
    one all-reduce. ``flag``, a one-element tensor, rides in the first bucket (no collective of
    its own) and comes back as its mean over the ranks, so it is > 0 when any rank's was.
    ``process_group=None`` is torch.distributed's default group, as in ``dist.all_reduce``.
    Every rank must call this with tensors of the same shapes, dtypes and order.
    """
    buckets: dict[tuple[torch.device, torch.dtype], list[int]] = {}
    for i, t in enumerate(tensors):
        buckets.setdefault((t.device, t.dtype), []).append(i)
    world = dist.get_world_size(process_group)
    means: dict[int, Tensor] = {}
    flag_mean: Tensor | None = None
    for (device, dtype), index in buckets.items():
        members = [tensors[i] for i in index]
        rider: Tensor | None = None  # the flag, in the first bucket only
        if flag is not None and flag_mean is None:
            rider = flag.detach().reshape(1).to(device=device, dtype=dtype)
            members.append(rider)
        # torch: _flatten_dense_tensors and _unflatten_dense_tensors are unannotated
        flat = _flatten_dense_tensors(members)  # type: ignore[no-untyped-call]
        flat.div_(world)
        dist.all_reduce(flat, op=dist.ReduceOp.SUM, group=process_group)
        views = _unflatten_dense_tensors(flat, members)  # type: ignore[no-untyped-call]
        if rider is not None:
            flag_mean = views[-1]
        for i, view in zip(index, views[:len(index)], strict=True):  # the flag rides last
            means[i] = view
    return [means[i] for i in range(len(tensors))], flag_mean
