"""Input encodings: instant-ngp's multiresolution hash grid and spherical harmonics for directions.

The hash grid (Müller et al. 2022, §3) keeps ``levels`` tables of ``2**log2_table_size``
feature vectors. Level l has resolution N_l = ⌊N_min · b^l⌋ with b = exp((ln N_max − ln N_min) /
(levels − 1)). A point's feature at a level is the trilinear interpolation of the features at
its cell's 8 corners; a coarse level whose (N_l + 1)³ corners fit in the table indexes them
one to one, a finer one hashes them: (x·1 ⊕ y·2654435761 ⊕ z·805459861) mod T.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["HashEncoding", "spherical_harmonics"]

PRIMES = (1, 2654435761, 805459861)


class HashEncoding(nn.Module):
    """Points in [0, 1]³, [N, 3], to features [N, levels · features_per_level]."""

    def __init__(self, levels: int = 12, features_per_level: int = 2, log2_table_size: int = 15,
                 base_resolution: int = 16, max_resolution: int = 512) -> None:
        super().__init__()
        for name, value, low in (("levels", levels, 1), ("features_per_level", features_per_level, 1),
                                 ("log2_table_size", log2_table_size, 4), ("base_resolution", base_resolution, 2)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"Invalid {name}: {value}")
        if isinstance(max_resolution, bool) or not isinstance(max_resolution, int) or max_resolution < base_resolution:
            raise ValueError(f"Invalid max_resolution: {max_resolution} (below base_resolution {base_resolution})")
        self.levels, self.features_per_level = levels, features_per_level
        self.table_size = 2**log2_table_size
        growth = math.exp((math.log(max_resolution) - math.log(base_resolution)) / max(levels - 1, 1))
        resolution = [math.floor(base_resolution * growth**level) for level in range(levels)]
        self.register_buffer("resolution", torch.tensor(resolution, dtype=torch.long), persistent=False)
        # Resolution grows with the level, so the one-to-one (dense) levels come first.
        self.dense_levels = sum((r + 1) ** 3 <= self.table_size for r in resolution)
        side = torch.tensor([r + 1 for r in resolution], dtype=torch.int32)
        self.register_buffer("dense_scale", torch.stack([torch.ones_like(side), side, side * side]), persistent=False)
        self.register_buffer("primes", torch.tensor([p % self.table_size for p in PRIMES], dtype=torch.int32),
                             persistent=False)
        self.register_buffer("offset", torch.arange(levels, dtype=torch.int32) * self.table_size, persistent=False)
        # instant-ngp's initialisation: small uniform features, so the MLP starts near a constant.
        self.table = nn.Parameter(torch.empty(levels * self.table_size, features_per_level).uniform_(-1e-4, 1e-4))

    @property
    def out_features(self) -> int:
        return self.levels * self.features_per_level

    def forward(self, points: Tensor) -> Tensor:
        n = points.shape[0]
        resolution = self.resolution.to(points.dtype)
        scaled = points.clamp(0, 1)[:, :, None] * resolution  # [N, 3, L]
        cell = torch.minimum(scaled.floor(), resolution - 1)  # a point on the far face: the last cell, frac 1
        frac = scaled - cell
        cell = cell.to(torch.int32)
        # Per axis, the two corners' index terms ([N, 2, L]); a corner's index combines one term
        # of each axis. Only the low log2(T) bits of a hash survive the modulo, and they depend only
        # on the low bits of its factors: primes reduced mod T keep int32 products exact.
        lo_hi = torch.stack([cell, cell + 1], dim=2)  # [N, 3, 2, L]
        dense = self.dense_levels
        terms_dense = lo_hi[..., :dense] * self.dense_scale[:, None, :dense]
        terms_hashed = lo_hi[..., dense:] * self.primes[:, None, None]
        ix, iy, iz = terms_dense.unbind(1)
        index_dense = ix[:, :, None, None] + iy[:, None, :, None] + iz[:, None, None, :]  # [N, 2, 2, 2, L]
        hx, hy, hz = terms_hashed.unbind(1)
        index_hashed = (hx[:, :, None, None] ^ hy[:, None, :, None] ^ hz[:, None, None, :]) & (self.table_size - 1)
        index = torch.cat([index_dense, index_hashed], dim=-1) + self.offset  # [N, 2, 2, 2, L]
        # Trilinear weights: frac on the corner's side of each axis, 1 − frac on the other.
        wx, wy, wz = torch.stack([1 - frac, frac], dim=2).unbind(1)  # each [N, 2, L]
        weight = wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]
        features = self.table.index_select(0, index.reshape(-1).long()).view(n, 8, self.levels, self.features_per_level)
        return (features * weight.view(n, 8, self.levels, 1)).sum(1).reshape(n, self.out_features)


def spherical_harmonics(directions: Tensor) -> Tensor:
    """Real spherical harmonics of degree < 4 (16 components) of unit directions [N, 3]."""
    x, y, z = directions.unbind(-1)
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814),
        -0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x,
        1.0925484305920792 * xy, -1.0925484305920792 * yz, 0.94617469575755997 * zz - 0.31539156525251999,
        -1.0925484305920792 * xz, 0.54627421529603959 * (xx - yy),
        0.59004358992664352 * y * (-3.0 * xx + yy), 2.8906114426405538 * xy * z,
        0.45704579946446572 * y * (1.0 - 5.0 * zz), 0.3731763325901154 * z * (5.0 * zz - 3.0),
        0.45704579946446572 * x * (1.0 - 5.0 * zz), 1.4453057213202769 * z * (xx - yy),
        0.59004358992664352 * x * (-xx + 3.0 * yy),
    ], dim=-1)
