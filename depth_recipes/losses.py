"""Training losses: L2 on valid pixels (the paper) and the authors' second-order smoothness."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["l2_loss", "second_order_smoothness", "DepthLoss"]


def l2_loss(pred: Tensor, gt: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean squared error over the valid pixels (all finite, positive ground truth by default)."""
    mask = torch.isfinite(gt) & (gt > 0)
    if valid is not None:
        mask = mask & valid.bool()
    if not bool(mask.any()):
        return pred.sum() * 0.0  # keeps the graph; no valid pixel contributes nothing
    return ((pred - torch.where(mask, gt, pred)) ** 2)[mask].mean()


def second_order_smoothness(depth: Tensor, image: Tensor | None = None) -> Tensor:
    """Mean |∂²d/∂x²| + |∂²d/∂y²| of the mean-normalised inverse depth.

    With ``image``, each term is down-weighted at image edges by exp(−|∂I|), as in
    edge-aware smoothness, so depth may bend where the image does.
    """
    disp = 1.0 / depth.clamp_min(1e-6)
    disp = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-6)
    dxx = (disp[..., :, 2:] - 2 * disp[..., :, 1:-1] + disp[..., :, :-2]).abs()
    dyy = (disp[..., 2:, :] - 2 * disp[..., 1:-1, :] + disp[..., :-2, :]).abs()
    if image is not None:
        dxx = dxx * torch.exp(-(image[..., :, 2:] - image[..., :, :-2]).abs().mean(1, keepdim=True))
        dyy = dyy * torch.exp(-(image[..., 2:, :] - image[..., :-2, :]).abs().mean(1, keepdim=True))
    return _mean_or_zero(dxx) + _mean_or_zero(dyy)


def _mean_or_zero(t: Tensor) -> Tensor:
    return t.sum() / max(t.numel(), 1)  # images narrower than 3 pixels have no second derivative


class DepthLoss(nn.Module):
    """``l2 + smoothness_weight · second-order smoothness`` (the authors' recipe uses 0.001)."""

    def __init__(self, smoothness_weight: float = 0.0, edge_aware: bool = True) -> None:
        super().__init__()
        if not smoothness_weight >= 0:
            raise ValueError(f"Invalid smoothness_weight: {smoothness_weight}")
        self.smoothness_weight = smoothness_weight
        self.edge_aware = edge_aware

    def forward(self, pred: Tensor, gt: Tensor, valid: Tensor | None = None,
                image: Tensor | None = None) -> Tensor:
        loss = l2_loss(pred, gt, valid)
        if self.smoothness_weight:
            loss = loss + self.smoothness_weight * second_order_smoothness(
                pred, image if self.edge_aware else None)
        return loss
