"""Seeds from keys: every random stream of a run, a render or a field is named, not drawn.

``seed_of("run", 3, "order", 0, 5)`` is the CRC-32 of ``"run/3/order/0/5"``: stable across
runs, processes and machines, so a resumed run, a cached render or a rank draws the same
numbers as the uninterrupted run, without touching torch's global generator.
"""

from __future__ import annotations

import zlib
from typing import Any

import torch

__all__ = ["seed_of", "generator_of"]


def seed_of(*keys: Any) -> int:
    """A 32-bit seed from ``keys`` (joined by ``/`` as strings)."""
    return zlib.crc32("/".join(map(str, keys)).encode())


def generator_of(*keys: Any) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``seed_of(*keys)``."""
    return torch.Generator().manual_seed(seed_of(*keys))
