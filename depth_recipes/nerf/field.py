"""The radiance field: a hash-grid encoding and two small MLPs, as in instant-ngp's NeRF.

Density: σ = exp(h₀) of a one-hidden-layer MLP on the hash features (instant-ngp's activation,
with the exponent clamped so a large step cannot overflow it); the MLP's other 15 outputs and
the spherical harmonics of the view direction feed a two-hidden-layer colour MLP with a
sigmoid. Points are mapped from the scene's box [low, high] to the grid's unit cube.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .encoding import HashEncoding, spherical_harmonics

__all__ = ["RadianceField"]


class RadianceField(nn.Module):
    """A radiance field in the scene box [`low`, `high`]: a multiresolution hash encoding (`HashEncoding`:
    `levels` levels of `features_per_level` features, tables of 2^`log2_table_size` entries, resolutions
    `base_resolution` … `max_resolution`) feeding a density MLP, and a colour MLP over its
    `geometry_features` and the view direction's spherical harmonics (`hidden` units wide).
    """
    def __init__(self, low: Tensor, high: Tensor, *, levels: int = 12, features_per_level: int = 2,
                 log2_table_size: int = 15, base_resolution: int = 16, max_resolution: int = 512,
                 hidden: int = 64, geometry_features: int = 15) -> None:
        super().__init__()
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != (3,) or high.shape != (3,) or not bool((high > low).all()):
            raise ValueError(f"Invalid scene box: low {low.tolist()}, high {high.tolist()}")
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.encoding = HashEncoding(levels, features_per_level, log2_table_size, base_resolution, max_resolution)
        self.density = nn.Sequential(nn.Linear(self.encoding.out_features, hidden), nn.ReLU(),
                                     nn.Linear(hidden, 1 + geometry_features))
        self.color = nn.Sequential(nn.Linear(geometry_features + 16, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                                   nn.ReLU(), nn.Linear(hidden, 3), nn.Sigmoid())

    def forward(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        """(σ [N], rgb [N, 3]) at world points [N, 3] seen along unit directions [N, 3]."""
        unit = (points - self.low) / (self.high - self.low)
        h = self.density(self.encoding(unit))
        sigma = torch.exp(h[:, 0].clamp(max=15.0))
        rgb = self.color(torch.cat([h[:, 1:], spherical_harmonics(directions)], dim=-1))
        return sigma, rgb
