"""Training one NeRF variant: the loss, the optimizer, checkpoints and exact resume, evaluation.

Each step draws ``rays_per_step`` rays uniformly from all training pixels and minimises

    L = mean ‖Ĉ(r) − C(r)‖² + λ · mean_{r ∈ D} |d̂(r) − d*(r)|

with Ĉ, d̂ the rendered colour and ray distance, d* the source's target distance and D the
drawn rays it supervises (``supervision``); λ is ``depth_weight``. Adam (lr 1e-2, β = (0.9,
0.99), ε = 1e-15, instant-ngp's) with the learning rate decaying exponentially to a tenth.

The rays and the stratified jitter of step k come from a generator seeded by (seed, k), so a
checkpoint needs only the field, Adam's state and the step: resuming ends bit-identical to an
uninterrupted run (same machine and device).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from ..files import atomic_write
from ..recipes.config import ConfigError
from ..seeds import generator_of, seed_of
from .field import RadianceField
from .rays import box_bounds, camera_rays
from .render import render_rays
from .supervision import true_distance
from .views import SceneViews, parse_scene

__all__ = ["NerfSettings", "RayBatch", "scene_rays", "train_field", "render_views", "evaluate_field"]


@dataclass(frozen=True)
class NerfSettings:
    """The protocol (the command's options and the fixed settings behind them)."""

    scene: str = "replica"  # PRESET[:ENVIRONMENT]; stored as "replica:14"
    train_views: int = 16
    test_views: int = 8
    size: tuple[int, int] = (64, 64)
    steps: int = 1500
    depth_weight: float = 0.1
    seed: int = 0
    rays_per_step: int = 512
    samples: int = 48
    importance: int = 0
    lr: float = 1e-2
    levels: int = 12
    log2_table_size: int = 15
    max_resolution: int = 512
    hidden: int = 64
    checkpoint_every: int = 250

    def __post_init__(self) -> None:
        if not isinstance(self.scene, str):
            raise ConfigError(f"Invalid scene: {self.scene!r}")
        preset, environment = parse_scene(self.scene)
        object.__setattr__(self, "scene", f"{preset}:{environment}")  # one name per room
        for name in ("train_views", "test_views", "steps", "rays_per_step", "samples", "levels", "hidden",
                     "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"Invalid {name.replace('_', ' ')}: {value!r} (a positive int)")
        if isinstance(self.importance, bool) or not isinstance(self.importance, int) or self.importance < 0:
            raise ConfigError(f"Invalid importance: {self.importance!r}")
        size = tuple(self.size)
        if len(size) != 2 or any(isinstance(s, bool) or not isinstance(s, int) or s < 8 for s in size):
            raise ConfigError(f"Invalid size: {self.size!r} (H W, each at least 8)")
        object.__setattr__(self, "size", size)
        weight = self.depth_weight
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight) or weight < 0:
            raise ConfigError(f"Invalid depth weight: {weight!r} (a finite number ≥ 0)")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"Invalid lr: {self.lr}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"Invalid seed: {self.seed!r}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass
class RayBatch:
    """Rays of some views, flattened: origins, directions [N, 3], near, far [N], colours [N, 3]."""

    origins: Tensor
    directions: Tensor
    near: Tensor
    far: Tensor
    colors: Tensor

    def to(self, device) -> RayBatch:
        return RayBatch(*(getattr(self, f.name).to(device) for f in dataclasses.fields(self)))


def scene_rays(views: list[dict], low: Tensor, high: Tensor) -> RayBatch:
    """Every pixel's ray of `views` (origins, directions, near and far bounds in the box [`low`, `high`],
    colours), concatenated into one `RayBatch`.
    """
    parts = []
    for view in views:
        h, w = view["image"].shape[-2:]
        origins, directions = camera_rays(view["intrinsics"], view["pose"], h, w)
        near, far = box_bounds(origins, directions, low, high)
        parts.append((origins, directions, near, far, view["image"].permute(1, 2, 0).reshape(-1, 3)))
    return RayBatch(*(torch.cat(p) for p in zip(*parts, strict=True)))


def build_field(settings: NerfSettings, scene: SceneViews) -> RadianceField:
    return RadianceField(scene.low, scene.high, levels=settings.levels, log2_table_size=settings.log2_table_size,
                         max_resolution=settings.max_resolution, hidden=settings.hidden)


def _lr(settings: NerfSettings, step: int) -> float:
    return settings.lr * 0.1 ** (step / settings.steps)


def train_field(settings: NerfSettings, scene: SceneViews, rays: RayBatch, targets: tuple[Tensor, Tensor] | None,
                folder: Path, device: torch.device, *, progress: bool | None = None, desc: str = "nerf",
                stop_after: int | None = None) -> tuple[RadianceField, dict]:
    """Train (or resume from ``folder/checkpoint.pt``) a field; returns it and its training stats.

    ``targets``: (d* [N], mask [N]) aligned with ``rays``, or None (colour only).
    ``stop_after`` ends the session after that many steps of this call, checkpointed (for tests
    of resume, as a kill would).
    """
    from tqdm.auto import tqdm

    with torch.random.fork_rng(devices=[]):  # the field's initialisation, without touching the caller's RNG
        torch.manual_seed(seed_of("nerf", settings.seed))
        field = build_field(settings, scene).to(device)
    optimizer = torch.optim.Adam(field.parameters(), lr=settings.lr, betas=(0.9, 0.99), eps=1e-15)
    checkpoint = folder / "checkpoint.pt"
    step, train_seconds, losses = 0, 0.0, []
    if checkpoint.is_file():
        state = torch.load(checkpoint, map_location=device, weights_only=True)
        if state.get("settings") != json.dumps(settings.to_dict(), sort_keys=True):
            raise ConfigError(f"{checkpoint} was written with other settings: remove it or use another --out")
        field.load_state_dict(state["field"])
        optimizer.load_state_dict(state["optimizer"])
        step, train_seconds, losses = state["step"], state["train_seconds"], json.loads(state["losses"])
    rays = rays.to(device)
    if targets is not None:
        distance, mask = (t.to(device) for t in targets)

    def save() -> None:
        state = {"field": field.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
                 "train_seconds": train_seconds, "losses": json.dumps(losses),
                 "settings": json.dumps(settings.to_dict(), sort_keys=True)}
        atomic_write(checkpoint, lambda p: torch.save(state, p))

    end = settings.steps if stop_after is None else min(settings.steps, step + stop_after)
    bar = tqdm(total=settings.steps, initial=step, desc=desc, leave=False, disable=None if progress is None
               else not progress)
    started = time.perf_counter()
    field.train()
    while step < end:
        g = generator_of(settings.seed, step)
        pick = torch.randint(0, rays.origins.shape[0], (settings.rays_per_step,), generator=g).to(device)
        for group in optimizer.param_groups:
            group["lr"] = _lr(settings, step)
        out = render_rays(field, rays.origins[pick], rays.directions[pick], rays.near[pick], rays.far[pick],
                          samples=settings.samples, importance=settings.importance, generator=g)
        color_loss = (out["color"] - rays.colors[pick]).square().mean()
        loss = color_loss
        if targets is not None and settings.depth_weight > 0:
            m = mask[pick].to(out["distance"].dtype)
            depth_loss = ((out["distance"] - distance[pick]).abs() * m).sum() / m.sum().clamp(min=1)
            loss = loss + settings.depth_weight * depth_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        if step % 50 == 0 or step == settings.steps:
            losses.append({"step": step, "loss": loss.item(), "color_mse": color_loss.item()})
        bar.update(1)
        if step % settings.checkpoint_every == 0 or step == end:
            train_seconds += time.perf_counter() - started
            started = time.perf_counter()
            save()
    bar.close()
    return field, {"steps": step, "train_seconds": train_seconds, "losses": losses}


@torch.no_grad()
def render_views(field: RadianceField, settings: NerfSettings, views: list[dict], low: Tensor, high: Tensor,
                 device: torch.device, chunk: int = 4096) -> tuple[Tensor, Tensor]:
    """Rendered colour [V, 3, H, W] and ray distance [V, H, W] of ``views`` (bin midpoints, no jitter)."""
    field.eval()
    colors, distances = [], []
    h, w = settings.size
    for view in views:
        rays = scene_rays([view], low, high).to(device)
        color, distance = [], []
        for i in range(0, rays.origins.shape[0], chunk):
            part = slice(i, i + chunk)
            out = render_rays(field, rays.origins[part], rays.directions[part], rays.near[part], rays.far[part],
                              samples=settings.samples, importance=settings.importance, jitter=False)
            color.append(out["color"].clamp(0, 1))
            distance.append(out["distance"])
        colors.append(torch.cat(color).reshape(h, w, 3).permute(2, 0, 1).cpu())
        distances.append(torch.cat(distance).reshape(h, w).cpu())
    return torch.stack(colors), torch.stack(distances)


def evaluate_field(colors: Tensor, distances: Tensor, views: list[dict]) -> dict[str, float]:
    """PSNR and SSIM (torchmetrics, data range 1, averaged over views) of rendered colours, and the
    error of rendered ray distance against the true one over valid pixels (pooled)."""
    from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure

    truth = torch.stack([v["image"] for v in views]).float()
    psnr = peak_signal_noise_ratio(colors, truth, data_range=1.0, reduction="none", dim=(1, 2, 3))
    ssim = structural_similarity_index_measure(colors, truth, data_range=1.0, reduction="none")
    distance = torch.stack([true_distance(v) for v in views])
    valid = torch.stack([v["valid"][0] for v in views])
    error = (distances - distance).abs()[valid]
    return {"psnr": float(psnr.mean()), "ssim": float(ssim.mean()), "depth_mae": float(error.mean()),
            "depth_rmse": float(error.square().mean().sqrt()),
            "depth_abs_rel": float((error / distance[valid]).mean())}
