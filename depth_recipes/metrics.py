"""The paper's depth evaluation protocol (supplement formulas, DistDepth's code).

For each image: the prediction is resized bilinearly to the ground truth's size; valid pixels
are those with finite ground truth in (min_valid_depth, cap] (default 0.01, DistDepth's
``gt > 0.01``; NYUv2's Eigen protocol uses 1e-3), inside ``valid`` and the crop; NaN
predictions become ``min_depth``; with ``median_scale`` the prediction is multiplied by
median(gt)/median(pred) over the valid pixels (zero-shot cross-dataset; numpy's median, the
mean of the two middle values for an even count; a median prediction ≤ 0 is an error, single
non-positive pixels are clamped); then the prediction is clamped to [min_depth, cap] (default
floor 1e-3, which must be > 0). Then, over the valid pixels,

    MAE = mean|p − g|          AbsRel = mean(|p − g| / g)     SqRel = mean((p − g)² / g)
    RMSE = √mean((p − g)²)     RMSE_log = √mean((ln p − ln g)²)
    δ_i = fraction with max(p/g, g/p) < 1.25^i,  i = 1, 2, 3.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["METRIC_NAMES", "EIGEN_CROP", "compute_depth_metrics", "DepthEvaluator", "median_scaled"]

METRIC_NAMES = ("mae", "abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
"""The metrics `compute_depth_metrics` returns, in order."""
EIGEN_CROP = (45, 471, 41, 601)  # NYUv2 rows 45:471, cols 41:601 of 480 × 640
"""Eigen's NYUv2 evaluation crop (top, bottom, left, right) of a 480 × 640 image: rows 45:471, columns 41:601."""

Crop = str | tuple[int, int, int, int] | None


def _as_tensor(x, name: str) -> Tensor:
    """A tensor (detached) or a numpy array (accepted, converted) as a float64 tensor."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    elif not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or a numpy array, got {type(x).__name__}")
    return x.detach()


def _as_batch(t: Tensor, name: str = "depth map") -> Tensor:
    """[H, W], [1, H, W], [B, H, W] or [B, 1, H, W] as [B, 1, H, W]."""
    if t.dim() == 2:
        return t[None, None]
    if t.dim() == 3:
        return t[:, None] if t.shape[0] != 1 else t[None]
    if t.dim() == 4 and t.shape[1] == 1:
        return t
    raise ValueError(f"Expected {name} shaped [H, W], [1, H, W], [B, H, W] or [B, 1, H, W], got {tuple(t.shape)}")


def _median(values: Tensor) -> Tensor:
    """The median as numpy computes it: the mean of the two middle values for an even count."""
    ordered = values.sort().values
    n = ordered.numel()
    return (ordered[(n - 1) // 2] + ordered[n // 2]) / 2


def median_scaled(pred: Tensor, gt: Tensor, valid: Tensor, *, cap: float = 10.0, min_depth: float = 1e-3) -> Tensor:
    """[B, 1, H, W] predictions each times median(gt) / median(pred) over its valid pixels, clamped to
    [min_depth, cap]: what the zero-shot protocol scores (for showing predictions as they are scored)."""
    scaled = pred.detach().clone()
    for b in range(pred.shape[0]):
        mask = valid[b].bool() & (gt[b] > 0)
        if mask.any():
            scaled[b] *= _median(gt[b][mask]) / _median(pred[b][mask])
    return scaled.clamp(min_depth, cap)


def _check_depths(cap: float, min_depth: float, min_valid_depth: float) -> None:
    for name, value in (("cap", cap), ("min_depth", min_depth), ("min_valid_depth", min_valid_depth)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                or not math.isfinite(value):
            raise ValueError(f"Invalid {name}: {value!r} (expected a finite number)")
    if not min_depth > 0:
        raise ValueError(f"Invalid min_depth: {min_depth} (the clamp floor must be > 0: log and ratios need it)")
    if not min_valid_depth >= 0:
        raise ValueError(f"Invalid min_valid_depth: {min_valid_depth} (must be ≥ 0)")
    if not cap > max(min_depth, min_valid_depth):
        raise ValueError(f"Invalid cap: {cap} (must exceed min_depth {min_depth} and "
                         f"min_valid_depth {min_valid_depth})")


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


def per_image_metrics(pred, gt, *, cap: float = 10.0, median_scale: bool = False, crop: Crop = None,
                      valid=None, min_depth: float = 1e-3, min_valid_depth: float = 0.01
                      ) -> tuple[list[dict[str, float]], list[int]]:
    """Metrics of every image in the batch and its valid-pixel count (images with none are skipped)."""
    _check_depths(cap, min_depth, min_valid_depth)
    pred = _as_batch(_as_tensor(pred, "pred"), "pred").double()
    gt = _as_batch(_as_tensor(gt, "gt"), "gt").double()
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"pred and gt differ in batch size: {pred.shape[0]} != {gt.shape[0]}")
    if pred.shape[-2:] != gt.shape[-2:]:
        pred = F.interpolate(pred, size=gt.shape[-2:], mode="bilinear", align_corners=False)
    mask = torch.isfinite(gt) & (gt > min_valid_depth) & (gt <= cap)
    mask &= _crop_mask(crop, *gt.shape[-2:], gt.device)
    if valid is not None:
        valid = _as_batch(_as_tensor(valid, "valid"), "valid")
        if valid.shape != gt.shape:
            raise ValueError(f"valid has shape {tuple(valid.shape)} as a batch, gt {tuple(gt.shape)}: "
                             "the mask must match the ground truth pixel for pixel")
        mask &= valid.to(gt.device).bool()
    results, counts = [], []
    for b in range(gt.shape[0]):
        m = mask[b, 0]
        n = int(m.sum())
        if n == 0:
            continue
        p = pred[b, 0].nan_to_num(nan=min_depth)  # ±inf become ±max and are clamped below
        if median_scale:
            median = _median(p[m])
            if not median > 0:
                raise ValueError(f"median_scale needs a positive median prediction over the valid pixels; "
                                 f"image {b} of the batch has median {float(median)}")
            p = p * (_median(gt[b, 0][m]) / median)
        p = p.clamp(min_depth, cap)
        results.append({k: float(v) for k, v in _per_image(p, gt[b, 0], m).items()})
        counts.append(n)
    return results, counts


def compute_depth_metrics(pred, gt, *, cap: float = 10.0, median_scale: bool = False, crop: Crop = None,
                          valid=None, min_depth: float = 1e-3, min_valid_depth: float = 0.01
                          ) -> dict[str, float]:
    """The eight metrics, averaged over the images of the batch (deltas as fractions in [0, 1]).

    ``pred`` and ``gt`` are [H, W], [1, H, W], [B, H, W] or [B, 1, H, W] metric depth, tensors
    or numpy arrays; ``crop`` is None, ``"eigen"`` (NYUv2) or (top, bottom, left, right);
    ``valid`` an extra mask of gt's shape (nonzero = valid). Valid pixels have ground truth in
    (min_valid_depth, cap]; predictions are clamped to [min_depth, cap].
    """
    evaluator = DepthEvaluator(cap=cap, median_scale=median_scale, crop=crop, min_depth=min_depth,
                               min_valid_depth=min_valid_depth)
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
                 min_depth: float = 1e-3, min_valid_depth: float = 0.01, pooling: str = "image") -> None:
        if pooling not in ("image", "pixel"):
            raise ValueError(f"Invalid pooling: {pooling!r} (expected 'image' or 'pixel')")
        _check_depths(cap, min_depth, min_valid_depth)
        _crop_mask(crop, 480, 640, None)  # an invalid crop is refused here, not at the first update
        self.options = dict(cap=cap, median_scale=median_scale, crop=crop, min_depth=min_depth,
                            min_valid_depth=min_valid_depth)
        self.pooling = pooling
        self.images: list[dict[str, float]] = []
        self.counts: list[int] = []

    def update(self, pred, gt, *, valid=None) -> None:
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
                mean = math.sqrt(sum(w * v * v for w, v in zip(weights, values, strict=True)) / total)
            else:
                mean = sum(w * v for w, v in zip(weights, values, strict=True)) / total
            out[name] = mean
        pixels = sum(self.counts)
        mean_abs = sum(n * r["mae"] for n, r in zip(self.counts, self.images, strict=True)) / pixels
        mean_sq = sum(n * r["mean_sq_error"] for n, r in zip(self.counts, self.images, strict=True)) / pixels
        out["error_var"] = max(mean_sq - mean_abs**2, 0.0)
        return out
