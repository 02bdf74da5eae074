"""Where and how a run executes: the device, torch.distributed, seeds, progress bars and the
machine a run is recorded as having trained on."""

from __future__ import annotations

import gc
import os
import platform
import random
import time
import zlib
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

import reptile_opt

from ..recipes.config import ConfigError

__all__ = ["resolve_device", "init_distributed", "shutdown_distributed", "seed_of", "seed_everything",
           "bars_disabled", "machine_info"]


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA, else MPS, else CPU) or a torch device name; ConfigError if unavailable."""
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"Invalid device: {name!r} (valid: auto, cpu, cuda, cuda:N, mps)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name} asked for, but CUDA is not available here")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device={name} asked for, but MPS is not available here")
    return device


# The default group this process joined in init_distributed, the only one shutdown_distributed
# destroys: a caller's own group (say, a script that calls cli.main) is the caller's to end.
_joined_group: Any = None


def init_distributed(device: str) -> tuple[int, int]:
    """(rank, world size): joins the process group torchrun describes (WORLD_SIZE > 1) if needed."""
    global _joined_group
    if not dist.is_initialized():
        if int(os.environ.get("WORLD_SIZE", 1)) <= 1:
            return 0, 1
        cuda = device.startswith("cuda") or device == "auto" and torch.cuda.is_available()
        dist.init_process_group("nccl" if cuda else "gloo")
        _joined_group = dist.group.WORLD
    return dist.get_rank(), dist.get_world_size()


def shutdown_distributed() -> None:
    """Destroys the process group that ``init_distributed`` joined, once the objects that held it
    are collected; a group the caller made stays.

    For the end of a process: a group (held by DDP or a local-mode ReptileOptimizer) still alive
    at interpreter exit has its gloo threads torn down during finalisation, which now and then
    aborts the process with SIGABRT.
    """
    global _joined_group
    if _joined_group is not None and dist.group.WORLD is _joined_group:  # WORLD is None once destroyed
        gc.collect()
        dist.destroy_process_group()
    _joined_group = None


def seed_of(*keys: Any) -> int:
    """A seed from keys (run seed, purpose, stage, epoch, ...): stable across runs and machines."""
    return zlib.crc32("/".join(map(str, keys)).encode())


def seed_everything(seed: int, deterministic: bool) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")


def bars_disabled(progress: bool | None) -> bool | None:
    """tqdm's ``disable`` for a ``progress`` flag: ``None`` (the default) hides bars when stderr
    is not a terminal."""
    return None if progress is None else not progress


def _cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device: torch.device) -> dict[str, Any]:
    """Where a process trains: host, CPU, threads, accelerator and versions, with the time.

    A seed fixes a run's trajectory only on one kind of host (kernels round differently across
    CPUs and builds), so a run folder records each process that trained it (machine.jsonl)."""
    return {
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": platform.node(), "cpu": _cpu_model(), "cores": os.cpu_count(), "threads": torch.get_num_threads(),
        "device": str(device), "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
        "reptile_opt": reptile_opt.__version__,
    }
