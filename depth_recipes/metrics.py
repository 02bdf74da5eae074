"""The paper's depth evaluation protocol (supplement formulas, DistDepth's code).

For each image: the prediction is resized bilinearly to the ground truth's size; valid pixels
are those with finite ground truth in (min_depth, cap] (and inside ``valid`` and the crop);
with ``median_scale`` the prediction is multiplied by median(gt)/median(pred) over the valid
pixels (zero-shot cross-dataset); the prediction is clamped to [min_depth, cap]. Then, over
the valid pixels,

    MAE = mean|p − g|          AbsRel = mean(|p − g| / g)     SqRel = mean((p − g)² / g)
    RMSE = √mean((p − g)²)     RMSE_log = √mean((ln p − ln g)²)
    δ_i = fraction with max(p/g, g/p) < 1.25^i,  i = 1, 2, 3.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["METRIC_NAMES", "EIGEN_CROP", "compute_depth_metrics", "DepthEvaluator"]

METRIC_NAMES = ("mae", "abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
EIGEN_CROP = (45, 471, 41, 601)  # NYUv2 rows 45:471, cols 41:601 of 480 × 640

Crop = str | tuple[int, int, int, int] | None


def _as_batch(t: Tensor) -> Tensor:
    """[H, W], [1, H, W] or [B, 1, H, W] as [B, 1, H, W]."""
    if t.dim() == 2:
        return t[None, None]
    if t.dim() == 3:
        return t[:, None] if t.shape[0] != 1 else t[None]
    if t.dim() == 4 and t.shape[1] == 1:
        return t
    raise ValueError(f"Expected a depth map shaped [H, W], [1, H, W] or [B, 1, H, W], got {tuple(t.shape)}")


def _crop_mask(crop: Crop, height: int, width: int, device) -> Tensor:
    mask = torch.zeros(height, width, dtype=torch.bool, device=device)
    if crop is None:
        mask[:] = True
        return mask
    if crop == "eigen":
        top, bottom, left, right = EIGEN_CROP
        # The crop is defined at 480 × 640; scale it to other resolutions.
        top, bottom = round(top * height / 480), round(bottom * height / 480)
        left, right = round(left * width / 640), round(right * width / 640)
    elif isinstance(crop, tuple) and len(crop) == 4:
        top, bottom, left, right = crop
    else:
        raise ValueError(f"Invalid crop: {crop!r} (expected None, 'eigen' or (top, bottom, left, right))")
    mask[top:bottom, left:right] = True
    return mask


def _per_image(pred: Tensor, gt: Tensor, mask: Tensor) -> dict[str, Tensor]:
    p, g = pred[mask], gt[mask]
    diff = p - g
    ratio = torch.maximum(p / g, g / p)
    return {
        "mae": diff.abs().mean(),
        "abs_rel": (diff.abs() / g).mean(),
        "sq_rel": (diff**2 / g).mean(),
        "rmse": (diff**2).mean().sqrt(),
        "rmse_log": ((p.log() - g.log()) ** 2).mean().sqrt(),
        "delta1": (ratio < 1.25).double().mean(),
        "delta2": (ratio < 1.25**2).double().mean(),
        "delta3": (ratio < 1.25**3).double().mean(),
        "mean_sq_error": (diff**2).mean(),  # for the pooled error variance
    }


def per_image_metrics(pred: Tensor, gt: Tensor, *, cap: float = 10.0, median_scale: bool = False,
                      crop: Crop = None, valid: Tensor | None = None, min_depth: float = 1e-3
                      ) -> tuple[list[dict[str, float]], list[int]]:
    """Metrics of every image in the batch and its valid-pixel count (images with none are skipped)."""
    pred, gt = _as_batch(pred.detach()).double(), _as_batch(gt.detach()).double()
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"pred and gt differ in batch size: {pred.shape[0]} != {gt.shape[0]}")
    if pred.shape[-2:] != gt.shape[-2:]:
        pred = F.interpolate(pred, size=gt.shape[-2:], mode="bilinear", align_corners=False)
    mask = torch.isfinite(gt) & (gt > min_depth) & (gt <= cap)
    mask &= _crop_mask(crop, *gt.shape[-2:], gt.device)
    if valid is not None:
        mask &= _as_batch(valid).bool()
    results, counts = [], []
    for b in range(gt.shape[0]):
        m = mask[b, 0]
        n = int(m.sum())
        if n == 0:
            continue
        p = pred[b, 0]
        if median_scale:
            p = p * (gt[b, 0][m].median() / p[m].median())
        p = p.nan_to_num(nan=min_depth).clamp(min_depth, cap)
        results.append({k: float(v) for k, v in _per_image(p, gt[b, 0], m).items()})
        counts.append(n)
    return results, counts


def compute_depth_metrics(pred: Tensor, gt: Tensor, *, cap: float = 10.0, median_scale: bool = False,
                          crop: Crop = None, valid: Tensor | None = None, min_depth: float = 1e-3
                          ) -> dict[str, float]:
    """The eight metrics, averaged over the images of the batch (deltas as fractions in [0, 1]).

    ``pred`` and ``gt`` are [H, W], [1, H, W] or [B, 1, H, W] metric depth; ``crop`` is None,
    ``"eigen"`` (NYUv2) or (top, bottom, left, right); ``valid`` an extra boolean mask.
    """
    evaluator = DepthEvaluator(cap=cap, median_scale=median_scale, crop=crop, min_depth=min_depth)
    evaluator.update(pred, gt, valid=valid)
    return {k: v for k, v in evaluator.compute().items() if k in METRIC_NAMES}


class DepthEvaluator:
    """Accumulates metrics over a dataset.

    ``pooling="image"`` averages per-image metrics (the paper's code); ``"pixel"`` weights each
    image by its valid pixels. ``compute()`` also reports ``"error_var"``, the variance of the
    absolute error |pred − gt| over all valid pixels of all images (the error variance the
    supplement quotes), and ``"images"``.
    """

    def __init__(self, *, cap: float = 10.0, median_scale: bool = False, crop: Crop = None,
                 min_depth: float = 1e-3, pooling: str = "image") -> None:
        if pooling not in ("image", "pixel"):
            raise ValueError(f"Invalid pooling: {pooling!r} (expected 'image' or 'pixel')")
        if not cap > min_depth:
            raise ValueError(f"Invalid cap: {cap} (must exceed min_depth {min_depth})")
        self.options = dict(cap=cap, median_scale=median_scale, crop=crop, min_depth=min_depth)
        self.pooling = pooling
        self.images: list[dict[str, float]] = []
        self.counts: list[int] = []

    def update(self, pred: Tensor, gt: Tensor, *, valid: Tensor | None = None) -> None:
        results, counts = per_image_metrics(pred, gt, valid=valid, **self.options)
        self.images += results
        self.counts += counts

    def compute(self) -> dict[str, float]:
        if not self.images:
            raise ValueError("DepthEvaluator has no image with valid ground truth")
        weights = self.counts if self.pooling == "pixel" else [1] * len(self.images)
        total = sum(weights)
        out: dict[str, float] = {"images": float(len(self.images))}
        for name in METRIC_NAMES:
            values = [r[name] for r in self.images]
            if self.pooling == "pixel" and name in ("rmse", "rmse_log"):  # pool squared errors
                mean = math.sqrt(sum(w * v * v for w, v in zip(weights, values)) / total)
            else:
                mean = sum(w * v for w, v in zip(weights, values)) / total
            out[name] = mean
        pixels = sum(self.counts)
        mean_abs = sum(n * r["mae"] for n, r in zip(self.counts, self.images)) / pixels
        mean_sq = sum(n * r["mean_sq_error"] for n, r in zip(self.counts, self.images)) / pixels
        out["error_var"] = max(mean_sq - mean_abs**2, 0.0)
        return out
