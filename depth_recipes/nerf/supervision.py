"""Depth supervision of the training views: none, the renderer's depth, or a depth model's.

Every source becomes a target distance d* along each training ray and a mask of the rays it
supervises. Planar depth z becomes d* = z·√(1 + ((u − cx)/fx)² + ((v − cy)/fy)²)
(``depth_recipes.geometry.depth_to_distance``) with the view's own intrinsics.

A depth model's prediction is masked (the ray gets colour loss only) where it is

* not finite;
* within 0.1 % of the model's ``min_depth`` or ``max_depth``: DepthNet's sigmoid output
  saturates there, so the value says "at least / at most", not a depth (a ``model.factory``
  model is checked so where it has ``min_depth`` and ``max_depth`` attributes);
* outside the ray's [near, far] (the scene's box): no surface of the scene can be there.

A depth model none of whose predictions supervises a ray is refused (its variant would be
``none``'s).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from ..geometry import depth_to_distance
from ..protocols import NonFinitePredictionError
from ..recipes.config import ConfigError

__all__ = ["DepthSource", "parse_depth_sources", "depth_targets", "true_distance", "SATURATION"]

SATURATION = 1e-3
"""Predicted depths within this fraction of the model's depth range's ends are saturated, and supervise no ray."""


@dataclass(frozen=True)
class DepthSource:
    """Where a NeRF's depth supervision comes from: `key` names it in results.json (`"none"`, `"gt"`, or a
    run folder's name), `path` is the depth model's run folder (None for none and gt).
    """
    key: str  # results.json's key: "none", "gt", or the run folder's name
    path: Path | None = None  # the run folder of a depth model


def parse_depth_sources(specs: list[str]) -> list[DepthSource]:
    """``none``, ``gt`` or run folders (checked now, before anything trains), keyed uniquely."""
    if not specs:
        raise ConfigError("Invalid --depth: give at least one of none, gt, RUN_DIR")
    sources = []
    for spec in specs:
        if spec in ("none", "gt"):
            sources.append(DepthSource(spec))
            continue
        path = Path(spec)
        if not path.is_dir():
            raise FileNotFoundError(f"Invalid --depth {spec}: no such run folder (valid: none, gt, a run folder)")
        from ..training import RunFolder

        run = RunFolder(path)
        if not run.started:
            raise ConfigError(f"Invalid --depth {spec}: " + ("holds neither model.safetensors nor checkpoint.pt"
                                                             if run.config.is_file() else
                                                             "not a run folder (no config.yaml)"))
        run.restore_config()  # a deleted config.yaml, from the config stored with the weights
        sources.append(DepthSource(path.resolve().name, path))
    keys = [s.key for s in sources]
    duplicates = sorted({k for k in keys if keys.count(k) > 1})
    if duplicates:
        raise ConfigError(f"Invalid --depth: the variant {duplicates[0]!r} is given twice (run folders are keyed "
                         "by their name)")
    return sources


def _intrinsics(view: dict) -> tuple[float, float, float, float]:
    k = view["intrinsics"]
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def true_distance(view: dict) -> Tensor:
    """The renderer's distance along each ray of a view, [H, W]."""
    return depth_to_distance(view["depth"][0].float(), *_intrinsics(view))


def predict_depth(run: Path, images: Tensor, device: torch.device) -> tuple[Tensor, float | None, float | None]:
    """A run folder's planar depth for images [V, 3, H, W] (run at its training size, resized back),
    and its model's (min_depth, max_depth): None where an own model has no such attributes. An
    unfinished run's latest checkpoint is used (a note on stderr says so); a model predicting
    non-finite depth (a diverged run) is refused, as ``eval`` refuses it, instead of supervising
    no ray."""
    import torch.nn.functional as F

    from ..recipes.config import load_config
    from ..training import build_model, load_weights, run_weights

    config = load_config(run / "config.yaml")
    weights = run_weights(run)
    if weights.name != "model.safetensors":
        print(f"note: {run} is unfinished: its latest checkpoint ({weights.name}) gives the depth, not final "
              "weights", file=sys.stderr)
    model = load_weights(build_model(config), weights).to(device).eval()
    size = tuple(config.data.size)
    with torch.no_grad():
        x = images.to(device)
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
        depth = model(x)
        if depth.shape[-2:] != images.shape[-2:]:
            depth = F.interpolate(depth, size=images.shape[-2:], mode="bilinear", align_corners=False)
    if not bool(torch.isfinite(depth).all()):
        bad = int((~torch.isfinite(depth)).sum())
        raise NonFinitePredictionError(f"Invalid --depth {run}: its model predicts non-finite depth ({bad} of "
                                       f"{depth.numel()} pixels of the training views); its weights ({weights.name}) "
                                       "hold NaN or inf (a diverged run?), so it supervises no NeRF")
    low, high = getattr(model, "min_depth", None), getattr(model, "max_depth", None)
    return depth[:, 0].cpu().float(), None if low is None else float(low), None if high is None else float(high)


def depth_weights(source: DepthSource) -> str | None:
    """The weights file a run folder's depth comes from (``model.safetensors`` or ``checkpoint.pt``)."""
    from ..training import run_weights

    return None if source.path is None else run_weights(source.path).name


def depth_targets(source: DepthSource, views: list[dict], near: Tensor, far: Tensor,
                  device: torch.device) -> tuple[Tensor, Tensor] | None:
    """(d* [V, H·W], mask [V, H·W]) of ``views`` for ``source``, or None for ``none``.

    ``near`` and ``far`` [V, H·W] are the rays' bounds in the scene's box.
    """
    if source.key == "none" and source.path is None:
        return None
    if source.path is None:  # gt: the renderer's planar depth and its valid mask
        planar = torch.stack([v["depth"][0] for v in views]).float()
        mask = torch.stack([v["valid"][0] for v in views])
    else:
        planar, low, high = predict_depth(source.path, torch.stack([v["image"] for v in views]), device)
        mask = torch.isfinite(planar)
        if low is not None:
            mask &= planar > low * (1 + SATURATION)
        if high is not None:
            mask &= planar < high * (1 - SATURATION)
    distance = torch.stack([depth_to_distance(planar[i], *_intrinsics(v)) for i, v in enumerate(views)])
    distance, mask = distance.reshape(len(views), -1), mask.reshape(len(views), -1)
    mask &= (distance >= near) & (distance <= far)
    if source.path is not None and not bool(mask.any()):
        raise ConfigError(f"Invalid --depth {source.path}: none of its model's {mask.numel()} predicted depths on the "
                          "training views supervises a ray (each is saturated at the model's min_depth or max_depth, "
                          "or outside the scene's near-far bounds), so its variant would train as 'none'; check the "
                          "run's model.min_depth/model.max_depth and that it was trained on this kind of scene")
    return torch.where(mask, distance, torch.zeros_like(distance)), mask
