"""Volume rendering (Max 1995; NeRF eq. 3) of colour and expected ray distance.

For samples t_1 < … < t_S on a ray with densities σ_i, δ_i = t_{i+1} − t_i (δ_S = far − t_S),
T_i = exp(−Σ_{j<i} σ_j δ_j) and w_i = T_i (1 − exp(−σ_i δ_i)). The weights sum to
1 − T_{S+1} ≤ 1, the opacity. Colour is Σ w_i c_i + (1 − Σ w_i)·background; the rendered
distance is Σ w_i t_i + (1 − Σ w_i)·far: light that nothing absorbed counts as reaching the
scene's bound, so a half-empty ray does not render as a surface near the camera.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .rays import importance_samples, stratified_samples

__all__ = ["render_weights", "composite", "render_rays"]


def render_weights(sigma: Tensor, t: Tensor, far: Tensor) -> Tensor:
    """The weights w_i [N, S] of densities ``sigma`` [N, S] at sorted distances ``t`` [N, S]."""
    delta = torch.cat([t[:, 1:], far[:, None]], dim=-1) - t
    optical = sigma * delta.clamp(min=0)
    # Exclusive cumulative sum: the transmittance reaching sample i, before it absorbs.
    absorbed_before = torch.cat([torch.zeros_like(optical[:, :1]), optical[:, :-1].cumsum(-1)], dim=-1)
    return torch.exp(-absorbed_before) * -torch.expm1(-optical)


def composite(weights: Tensor, rgb: Tensor, t: Tensor, far: Tensor, background: float = 0.0
              ) -> dict[str, Tensor]:
    """Colour [N, 3], distance [N] and opacity [N] of a ray batch from its weights."""
    opacity = weights.sum(-1)
    remainder = 1 - opacity
    color = (weights[..., None] * rgb).sum(-2) + remainder[:, None] * background
    distance = (weights * t).sum(-1) + remainder * far
    return {"color": color, "distance": distance, "opacity": opacity}


def render_rays(field, origins: Tensor, directions: Tensor, near: Tensor, far: Tensor, *, samples: int,
                importance: int = 0, generator: torch.Generator | None = None, jitter: bool = True,
                background: float = 0.0) -> dict[str, Tensor]:
    """Render rays [N, 3] through ``field``: ``samples`` stratified distances in [near, far], plus
    ``importance`` more drawn from the weights of a first, gradient-free pass (NeRF's hierarchical
    sampling with one field)."""
    t = stratified_samples(near, far, samples, generator=generator, jitter=jitter)
    if importance:
        with torch.no_grad():
            sigma, _ = _query(field, origins, directions, t)
            coarse = render_weights(sigma, t, far)
        extra = importance_samples(t, coarse, far, importance, generator=generator, jitter=jitter)
        t = torch.sort(torch.cat([t, extra], dim=-1), dim=-1).values
    sigma, rgb = _query(field, origins, directions, t)
    weights = render_weights(sigma, t, far)
    return composite(weights, rgb, t, far, background)


def _query(field, origins: Tensor, directions: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    n, s = t.shape
    points = origins[:, None, :] + directions[:, None, :] * t[..., None]
    sigma, rgb = field(points.reshape(-1, 3), directions[:, None, :].expand(n, s, 3).reshape(-1, 3))
    return sigma.view(n, s), rgb.view(n, s, 3)
