"""Training losses: L2 on valid pixels (the paper) and the authors' second-order smoothness."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["REDUCTIONS", "l2_loss", "second_order_smoothness", "DepthLoss"]


REDUCTIONS = ("image", "pixel")
"""The reductions of `l2_loss`: `image` (the paper's eq. 1, every image weighs the same) or `pixel`
(one mean over the batch's valid pixels)."""


def l2_loss(pred: Tensor, gt: Tensor, valid: Tensor | None = None, *, reduction: str = "image") -> Tensor:
    """Squared error over the valid pixels: finite, positive ground truth (and ``valid``).

    ``reduction="image"`` (default) is the paper's eq. 1, (1/K)·Σ_k mean over image k's valid
    pixels of (pred − gt)²: every image weighs the same, however many valid pixels it has, and an
    image with none contributes zero (it still counts in K). ``reduction="pixel"`` is one mean
    over all valid pixels of the batch. ``pred`` and ``gt`` are B × C × H × W (the images are
    along dim 0) or a single image of fewer dims; ``valid`` has gt's shape. With no valid pixel
    at all the loss is a zero that keeps the graph. Invalid pixels get zero gradient, even where
    ``pred`` is not finite.
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"Invalid reduction: {reduction!r} (expected one of {REDUCTIONS})")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt differ in shape: {tuple(pred.shape)} != {tuple(gt.shape)}")
    mask = torch.isfinite(gt) & (gt > 0)
    if valid is not None:
        if valid.shape != gt.shape:
            raise ValueError(f"valid has shape {tuple(valid.shape)}, gt {tuple(gt.shape)}")
        mask = mask & valid.bool()
    diff = torch.where(mask, pred - torch.where(mask, gt, 0).to(pred.dtype), 0)
    squared = (diff**2).reshape(pred.shape[0] if pred.dim() == 4 else 1, -1)
    counts = mask.reshape(squared.shape).sum(1)
    if reduction == "pixel":
        return squared.sum() / counts.sum().clamp_min(1)
    return (squared.sum(1) / counts.clamp_min(1)).mean()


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
    """``l2 + smoothness_weight · second-order smoothness`` (the authors' recipe uses 0.001).

    ``reduction`` is `l2_loss`'s (default ``"image"``, the paper's eq. 1).
    """

    def __init__(self, smoothness_weight: float = 0.0, edge_aware: bool = True, *,
                 reduction: str = "image") -> None:
        super().__init__()
        if not smoothness_weight >= 0:
            raise ValueError(f"Invalid smoothness_weight: {smoothness_weight}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"Invalid reduction: {reduction!r} (expected one of {REDUCTIONS})")
        self.smoothness_weight = smoothness_weight
        self.edge_aware = edge_aware
        self.reduction = reduction

    def forward(self, pred: Tensor, gt: Tensor, valid: Tensor | None = None,
                image: Tensor | None = None) -> Tensor:
        loss = l2_loss(pred, gt, valid, reduction=self.reduction)
        if self.smoothness_weight:
            loss = loss + self.smoothness_weight * second_order_smoothness(
                pred, image if self.edge_aware else None)
        return loss
