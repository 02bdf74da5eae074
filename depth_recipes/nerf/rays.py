"""Camera rays of pinhole views, their near/far bounds in the scene's box, and samples along them.

A pixel (row v, column u) has its centre at (u, v) (OpenCV's convention, as in
``depth_recipes.geometry``); its ray leaves the camera centre along R · ((u − cx)/fx,
(v − cy)/fy, 1), normalised, with R the camera-to-world rotation. Distances along a ray are
therefore Euclidean distances from the optical centre: the quantity a NeRF renders as depth,
and what planar depth becomes under ``depth_recipes.geometry.depth_to_distance``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["camera_rays", "box_bounds", "stratified_samples", "importance_samples"]


def camera_rays(intrinsics: Tensor, pose: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """(origins, unit directions), each [H·W, 3] in row-major pixel order, of a pinhole view.

    ``intrinsics`` is the 3 × 3 K (skew included), ``pose`` the 4 × 4 camera-to-world matrix
    (camera x right, y down, z forward).
    """
    if tuple(intrinsics.shape) != (3, 3) or tuple(pose.shape) != (4, 4):
        raise ValueError(f"Invalid camera: intrinsics {tuple(intrinsics.shape)} (expected 3 × 3), "
                         f"pose {tuple(pose.shape)} (expected 4 × 4)")
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                          indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(-1, 3)
    camera = pixels @ torch.linalg.inv(intrinsics.double()).T  # z = 1: planar depth 1
    directions = camera @ pose[:3, :3].double().T
    directions = directions / directions.norm(dim=-1, keepdim=True)
    origins = pose[:3, 3].double().expand_as(directions)
    dtype = pose.dtype if pose.is_floating_point() else torch.float32
    return origins.to(dtype).contiguous(), directions.to(dtype)


def box_bounds(origins: Tensor, directions: Tensor, low: Tensor, high: Tensor, *,
               min_near: float = 0.05) -> tuple[Tensor, Tensor]:
    """(near, far) [N] of rays through the axis-aligned box [low, high] (a slab test).

    A ray starting inside the box (a camera in a room) has near = ``min_near``, far = where it
    leaves the box. A ray that misses the box gets near = far: an empty interval, nothing rendered.
    """
    safe = torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t_low, t_high = (low - origins) / safe, (high - origins) / safe
    enter = torch.minimum(t_low, t_high).amax(-1).clamp(min=min_near)
    leave = torch.maximum(t_low, t_high).amin(-1)
    leave = torch.where(leave > enter, leave, enter)
    return enter, leave


def stratified_samples(near: Tensor, far: Tensor, count: int, *, generator: torch.Generator | None = None,
                       jitter: bool = True) -> Tensor:
    """Distances [N, count], one uniform draw in each of ``count`` equal bins of [near, far] per ray.

    ``jitter=False`` takes the bins' midpoints (evaluation). Sorted along each ray.
    """
    if count < 1:
        raise ValueError(f"Invalid samples per ray: {count}")
    offset = (torch.rand(near.shape[0], count, generator=generator, dtype=near.dtype).to(near.device)
              if jitter else torch.full((near.shape[0], count), 0.5, dtype=near.dtype, device=near.device))
    fraction = (torch.arange(count, dtype=near.dtype, device=near.device) + offset) / count
    return near[:, None] + (far - near)[:, None] * fraction


def importance_samples(t: Tensor, weights: Tensor, far: Tensor, count: int, *,
                       generator: torch.Generator | None = None, jitter: bool = True) -> Tensor:
    """``count`` distances [N, count] drawn from the piecewise-constant pdf of ``weights`` over the
    intervals [t_i, t_{i+1}) (the last up to ``far``): NeRF's hierarchical sampling, by inverse CDF."""
    edges = torch.cat([t, far[:, None]], dim=-1)  # [N, S + 1]
    pdf = weights.detach() + 1e-5  # a floor keeps empty rays sampling uniformly
    pdf = pdf / pdf.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), pdf.cumsum(-1)], dim=-1).clamp(max=1.0)
    if jitter:
        u = torch.rand(t.shape[0], count, generator=generator, dtype=t.dtype).to(t.device)
    else:
        u = ((torch.arange(count, dtype=t.dtype, device=t.device) + 0.5) / count).expand(t.shape[0], count)
    u = u.contiguous()
    upper = torch.searchsorted(cdf, u, right=True).clamp(1, edges.shape[-1] - 1)
    lower = upper - 1
    c0, c1 = cdf.gather(-1, lower), cdf.gather(-1, upper)
    e0, e1 = edges.gather(-1, lower), edges.gather(-1, upper)
    share = ((u - c0) / (c1 - c0).clamp(min=1e-12)).clamp(0, 1)
    return e0 + share * (e1 - e0)
