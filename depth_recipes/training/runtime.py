"""Where and how a run executes: the device, torch.distributed, seeds, progress bars and the
machine a run is recorded as having trained on."""

from __future__ import annotations

import contextlib
import gc
import os
import platform
import random
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

import reptile_opt

from ..recipes.config import ConfigError
from ..seeds import seed_of

__all__ = ["resolve_device", "init_distributed", "shutdown_distributed", "seed_of", "seed_everything",
           "deterministic_algorithms", "bars_disabled", "machine_info", "Precision", "resolve_precision",
           "bf16_native"]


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
    if device.type == "meta":  # shapes without data: nothing trains or predicts there
        raise ConfigError(f"Invalid device: {name!r} (the meta device holds no data; valid: auto, cpu, cuda, "
                          "cuda:N, mps)")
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


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (a model's initialisation draws from torch's)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@contextlib.contextmanager
def deterministic_algorithms(enabled: bool = True) -> Iterator[None]:
    """torch's deterministic algorithms (warn-only) and no cuDNN autotuning inside the block; the
    process's settings as they were after it, so a run inside a user's program changes nothing
    there."""
    if not enabled:
        yield
        return
    before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
              torch.backends.cudnn.benchmark)
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # read when CUDA starts: harmless after
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])
        torch.backends.cudnn.benchmark = before[2]


def bars_disabled(progress: bool | None) -> bool | None:
    """tqdm's ``disable`` for a ``progress`` flag: ``None`` (the default) hides bars when stderr
    is not a terminal."""
    return None if progress is None else not progress


@dataclass(frozen=True)
class Precision:
    """How a stage's forward passes and losses run: under ``torch.autocast(device_type, dtype)``
    (``dtype`` None: fp32, no autocast), the weights, gradients and optimizer states staying fp32;
    fp16 steps through a ``torch.amp.GradScaler``."""

    name: str  # the config's value: fp32, bf16, fp16
    device_type: str
    dtype: torch.dtype | None

    def autocast(self) -> AbstractContextManager[Any]:
        return torch.autocast(self.device_type, dtype=self.dtype, enabled=self.dtype is not None)

    @property
    def scaled(self) -> bool:
        """Whether the losses are scaled (fp16: its 5-bit exponent underflows small gradients)."""
        return self.dtype == torch.float16


PRECISION_DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_precision(name: str, device: torch.device) -> Precision:
    """The config's ``precision`` on ``device``; fp16 needs CUDA (a ConfigError elsewhere)."""
    if name == "fp16" and device.type != "cuda":
        raise ConfigError(f"precision=fp16 needs a CUDA device (this run's device is {device.type}); "
                          "use precision=bf16 or precision=fp32")
    return Precision(name, device.type, PRECISION_DTYPES[name])


def bf16_native(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 matmuls natively (CUDA: Ampere and later; CPU: AVX512-BF16
    or AMX, through oneDNN) rather than emulating them, more slowly than fp32."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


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
