"""Your own depth network through every recipe: a small UNet written here, no timm, no DepthNet.

``model.factory`` names a function returning an ``nn.Module`` that maps images B × 3 × H × W (RGB
in [0, 1]) to depth B × 1 × H × W in metres; ``model.factory_args`` are its keyword arguments.
From the repository root::

    depth-recipes run meta_init model.factory=examples.own_model:build \\
        'model.factory_args={width: 16, levels: 3}' preset=bench --out runs/own_unet

(or ``model.factory=examples/own_model.py:build`` from anywhere). The optional hooks the recipes
use, both shown here (docs/models.md, "Your own model"):

* ``set_init_depth(depth)``: called once, before training, with the training set's median depth
  (or ``model.init_depth``), so the untrained network starts at the scene's scale;
* ``min_depth`` / ``max_depth`` attributes: the output range, where the NeRF command masks
  saturated predictions.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["UNet", "build"]


def _block(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm2d(out_channels),
                         nn.ReLU(inplace=True), nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


class UNet(nn.Module):
    """A plain UNet: ``levels`` 2× poolings with ``width`` · 2^level channels, skips, bilinear
    upsampling, and a sigmoid mapped to depth in [min_depth, max_depth] through inverse depth."""

    def __init__(self, width: int = 16, levels: int = 3, min_depth: float = 0.1, max_depth: float = 10.0) -> None:
        super().__init__()
        if width < 1 or levels < 1 or not 0 < min_depth < max_depth:
            raise ValueError(f"Invalid UNet: width={width}, levels={levels}, depth range [{min_depth}, {max_depth}]")
        widths = [width * 2**level for level in range(levels + 1)]
        self.down = nn.ModuleList(_block(c_in, c_out) for c_in, c_out in zip([3, *widths[:-1]], widths, strict=True))
        self.up = nn.ModuleList(_block(widths[i + 1] + widths[i], widths[i]) for i in reversed(range(levels)))
        self.head = nn.Conv2d(width, 1, 1)
        self.min_depth, self.max_depth = min_depth, max_depth

    def set_init_depth(self, depth: float) -> None:
        """Start at ``depth`` metres everywhere: the head's bias, its sigmoid mapped back."""
        disp = (1 / depth - 1 / self.max_depth) / (1 / self.min_depth - 1 / self.max_depth)
        nn.init.constant_(self.head.bias, math.log(disp / (1 - disp)))

    def forward(self, image: Tensor) -> Tensor:
        x, skips = image * 2 - 1, []
        for index, down in enumerate(self.down):
            x = down(x if index == 0 else F.max_pool2d(x, 2, ceil_mode=True))
            skips.append(x)
        for up, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = up(torch.cat([x, skip], dim=1))
        disp = torch.sigmoid(self.head(x))
        return 1 / (1 / self.max_depth + (1 / self.min_depth - 1 / self.max_depth) * disp)


def build(**kwargs) -> UNet:
    """The factory ``model.factory=examples.own_model:build`` names; kwargs: ``model.factory_args``."""
    return UNet(**kwargs)
