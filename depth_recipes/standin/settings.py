"""What decides a stand-in's weights: ``StandinSettings`` (hashed into its cache name) and the
per-family defaults."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass

__all__ = ["StandinError", "StandinSettings", "DEFAULTS", "GENERATOR_VERSION"]

# Part of every settings hash: bump it when the images or the training loop change, so that a
# cache made by older code is never taken for the new one.
GENERATOR_VERSION = 1
"""Part of every settings hash: bumped when the images or the training loop change, so an older cache
is never taken for the new one."""


class StandinError(ValueError):
    """A bad setting or weights file; the message is one line that names it."""


@dataclass(frozen=True)
class StandinSettings:
    """Everything that decides a stand-in's weights (its cache file is named by their hash).

    Args:
        encoder: a timm model name (it is trained as a ``len(CLASSES)``-way classifier).
        size: the square image size in pixels.
        steps: optimizer steps (one fresh batch each); ``None``: `DEFAULTS` of the
            encoder's family (ConvNeXts take half a ResNet-18's time per step, and get more).
        seed: the seed of the model's init and of the training images (the held-out images
            have their own stream and do not depend on it).
        batch_size: AdamW's batch size.
        lr: AdamW's peak learning rate (5 % linear warm-up, then cosine to zero; ``None``:
            `DEFAULTS`).
        weight_decay: AdamW's decoupled weight decay.
        layer_scale_init: timm's ``ls_init_value`` for encoders with layer scale; ``None``:
            0.1 for ConvNeXts (timm's own 1e-6 starts every block switched off), not passed for
            other encoders.
        heldout: the number of held-out images the accuracy is measured on.
    """

    encoder: str
    size: int = 64
    steps: int | None = None
    seed: int = 0
    batch_size: int = 64
    lr: float | None = None
    weight_decay: float = 0.05
    layer_scale_init: float | None = None
    heldout: int = 1024

    def __post_init__(self) -> None:
        import timm

        if not timm.is_model(self.encoder.split(".")[0]):
            raise StandinError(f"Unknown encoder {self.encoder!r} (timm.list_models() lists all)")
        for key, value in DEFAULTS[_family(self.encoder)].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        if self.size < 32:  # five stride-2 stages need at least 32 pixels
            raise StandinError(f"Invalid size: {self.size} (at least 32)")
        if self.steps < 1:
            raise StandinError(f"Invalid steps: {self.steps}")
        if self.batch_size < 2:  # BatchNorm needs two samples
            raise StandinError(f"Invalid batch_size: {self.batch_size} (at least 2)")
        if not 0 < self.lr < math.inf:
            raise StandinError(f"Invalid lr: {self.lr}")
        if not 0 <= self.weight_decay < math.inf:
            raise StandinError(f"Invalid weight_decay: {self.weight_decay}")
        if self.layer_scale_init is not None and not 0 < self.layer_scale_init < math.inf:
            raise StandinError(f"Invalid layer_scale_init: {self.layer_scale_init}")
        if self.heldout < 1:
            raise StandinError(f"Invalid heldout: {self.heldout}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def hash(self) -> str:
        text = json.dumps({**self.to_dict(), "version": GENERATOR_VERSION}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def _family(encoder: str) -> str:
    from timm.models import model_entrypoint

    return "convnext" if model_entrypoint(encoder.split(".")[0]).__module__.endswith(".convnext") else "other"


# The settings left at None, per encoder family: about 5 minutes of one CPU thread at 64 × 64 for
# resnet18 and convnext_atto (docs/standin.md has the measurements).
DEFAULTS = {
    "convnext": {"steps": 600, "lr": 2e-3, "layer_scale_init": 0.1},
    "other": {"steps": 400, "lr": 2e-3},
}
"""The settings left at `None`, by encoder family (`convnext` or `other`)."""
