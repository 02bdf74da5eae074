"""Camera geometry: planar depth ↔ Euclidean distance, back-projection, PLY point clouds.

Pixel (row v, column u) has its centre at image coordinates (u, v) (OpenCV's convention), so a
centred principal point of a W × H image is cx = (W − 1)/2, cy = (H − 1)/2. Hypersim's
conversion (x = linspace(−W/2 + 0.5, W/2 − 0.5, W), z = f) is this with fx = fy = f.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .files import atomic_write_bytes

__all__ = ["ray_norms", "depth_to_distance", "distance_to_depth", "backproject", "write_ply"]


def ray_norms(height: int, width: int, fx: float, fy: float, cx: float, cy: float, *,
              dtype=torch.float32, device=None) -> Tensor:
    """‖((u − cx)/fx, (v − cy)/fy, 1)‖ per pixel, [H, W]: distance per unit of planar depth."""
    u = torch.arange(width, dtype=torch.float64, device=device)
    v = torch.arange(height, dtype=torch.float64, device=device)
    x = ((u - cx) / fx)[None, :]
    y = ((v - cy) / fy)[:, None]
    return torch.sqrt(x**2 + y**2 + 1.0).to(dtype)


def depth_to_distance(depth: Tensor, fx: float, fy: float, cx: float, cy: float) -> Tensor:
    """Planar z-depth (..., H, W) to distance from the optical centre (what NeRF rays measure)."""
    return depth * ray_norms(*depth.shape[-2:], fx, fy, cx, cy, dtype=depth.dtype, device=depth.device)


def distance_to_depth(distance: Tensor, fx: float, fy: float, cx: float, cy: float) -> Tensor:
    """Distance from the optical centre (Hypersim's ``depth_meters``) to planar z-depth."""
    return distance / ray_norms(*distance.shape[-2:], fx, fy, cx, cy, dtype=distance.dtype,
                                device=distance.device)


def backproject(depth: Tensor, intrinsics: Tensor, image: Tensor | None = None,
                valid: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """Camera-frame points [N, 3] of the valid pixels of a [H, W] (or [1, H, W]) depth map.

    A point is depth · K⁻¹ (u, v, 1) (the full inverse, skew included). ``image`` ([3, H, W] in
    [0, 1]) gives each point its colour ([N, 3]). Invalid pixels (non-finite or ≤ 0 depth, or
    False in ``valid``) are left out.
    """
    depth = depth.reshape(depth.shape[-2:])
    h, w = depth.shape
    if tuple(intrinsics.shape) != (3, 3):
        raise ValueError(f"intrinsics must be one 3 × 3 matrix, got {tuple(intrinsics.shape)}")
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                          indexing="ij")
    mask = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        mask &= valid.reshape(h, w).bool()
    on_cpu = mask.cpu()
    pixels = torch.stack([u[on_cpu], v[on_cpu], torch.ones_like(u[on_cpu])], dim=1)
    rays = pixels @ torch.linalg.inv(intrinsics.detach().cpu().double()).T  # skew included; z = 1
    points = rays.to(device=depth.device, dtype=depth.dtype) * depth[mask][:, None]
    colors = None if image is None else image.reshape(3, h, w).permute(1, 2, 0)[mask]
    return points, colors


def write_ply(path: str | os.PathLike, points: Tensor, colors: Tensor | None = None) -> Path:
    """Write a binary little-endian PLY (float32 x, y, z; uint8 red, green, blue), atomically."""
    path = Path(path)
    points_np = points.detach().cpu().numpy().astype("<f4")
    if points_np.ndim != 2 or points_np.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got {points_np.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(points_np), dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = points_np.T
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points_np)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        rgb = (colors.detach().cpu().clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        vertices["red"], vertices["green"], vertices["blue"] = rgb.T
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    return atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes())
