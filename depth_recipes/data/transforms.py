"""Transforms that keep image, depth, valid mask, intrinsics (and pose) aligned.

Every transform takes a dataset *item* or a collated *batch*:

* an item: ``image`` (3 × H × W), ``depth`` (1 × H × W), ``valid`` (1 × H × W bool),
  ``intrinsics`` (3 × 3, pixels, pixel centres at integer coordinates), optionally ``pose``
  (camera-to-world, 4 × 4);
* a batch (what a ``DataLoader`` collates, and what ``FineGrainedTasks(augment=...)`` hands
  over): the same keys with a leading batch axis, B × 3 × H × W, B × 1 × H × W, B × 3 × 3 and
  B × 4 × 4.

Other entries (``name``, ...) pass through. Only ``image`` is required. Random transforms draw
*per sample*: in a batch every sample gets its own flip, crop offset, jitter factors and noise,
its own intrinsics update, and colour statistics of its own image only. Inputs are never
modified in place (``FineGrainedTasks`` serves the same batch at every inner step).

`TaskAugmentation` is the supplement's task augmentation (flips, colour jitter, mild
depth noise) for ``FineGrainedTasks(augment=...)``.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["Compose", "Resize", "CenterCrop", "RandomCrop", "RandomHorizontalFlip", "ColorJitter",
           "DepthNoise", "TaskAugmentation", "check_size"]

Sample = dict  # an item or a batch
# Per-sample tensors and their dimensions without the batch axis.
_DIMS = {"image": 3, "depth": 3, "valid": 3, "intrinsics": 2, "pose": 2}
_SPATIAL = ("image", "depth", "valid")
_GREY = (0.2989, 0.587, 0.114)  # ITU-R 601 luma, as torchvision's rgb_to_grayscale


def check_size(name: str, size: object) -> tuple[int, int]:
    """(H, W) from two positive ints, or one int for a square; ValueError/TypeError otherwise."""
    message = f"Invalid {name}: {size!r} (expected (H, W), two positive ints, or one int for a square)"
    if isinstance(size, bool) or isinstance(size, (str, bytes)):
        raise TypeError(message)
    if not isinstance(size, (list, tuple)):
        try:
            size = (operator.index(size),) * 2
        except TypeError:
            raise TypeError(message) from None
    if len(size) != 2 or any(isinstance(v, bool) for v in size):
        raise TypeError(message)
    try:
        h, w = (operator.index(v) for v in size)
    except TypeError:
        raise TypeError(message) from None
    if h < 1 or w < 1:
        raise ValueError(f"Invalid {name}: {size!r} (H and W must be ≥ 1)")
    return h, w


def _check_spread(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < math.inf:
        raise ValueError(f"Invalid {name}: {value!r} (expected a finite number ≥ 0)")
    return float(value)


def _to_batch(sample: Sample) -> tuple[Sample, bool]:
    """The sample as a batch (a single item gains a batch axis of 1), and whether it was one."""
    if not isinstance(sample, dict) or not isinstance(sample.get("image"), Tensor):
        raise TypeError(f"Expected a dict with an 'image' tensor, got {type(sample).__name__}")
    if sample["image"].dim() not in (3, 4):
        raise ValueError(f"Expected image 3 × H × W (an item) or B × 3 × H × W (a batch), "
                         f"got {tuple(sample['image'].shape)}")
    batched = sample["image"].dim() == 4
    out = dict(sample)
    if not batched:
        for key in _DIMS:
            if isinstance(out.get(key), Tensor):
                out[key] = out[key][None]
    b, _, h, w = out["image"].shape
    expected = {"depth": (b, 1, h, w), "valid": (b, 1, h, w), "intrinsics": (b, 3, 3), "pose": (b, 4, 4)}
    for key, shape in expected.items():
        if key in out and tuple(out[key].shape) != shape:
            what = f"a batch of {b}" if batched else "an item"
            raise ValueError(f"Expected {key} of shape {shape[1:] if not batched else shape} for {what} "
                             f"with image {tuple(sample['image'].shape)}, got {tuple(sample[key].shape)}")
    return out, batched


def _from_batch(batch: Sample, batched: bool) -> Sample:
    if batched:
        return batch
    return {k: v[0] if k in _DIMS and isinstance(v, Tensor) else v for k, v in batch.items()}


def _batch_transform(fn: Callable[[Sample], Sample]) -> Callable[[object, Sample], Sample]:
    """``__call__`` from a method on batches: items are wrapped into a batch of one and back."""

    def __call__(self, sample: Sample) -> Sample:
        batch, batched = _to_batch(sample)
        out = fn(self, batch)
        return sample if out is batch else _from_batch(out, batched)

    __call__.__doc__ = fn.__doc__
    return __call__


def _draw(draw: Callable[..., Tensor], shape: tuple[int, ...], generator: torch.Generator | None,
          device: torch.device, **kwargs) -> Tensor:
    """Random numbers on the generator's device (the default one without), moved to ``device``."""
    where = generator.device if generator is not None else device
    return draw(*kwargs.pop("args", ()), shape, generator=generator, device=where, **kwargs).to(device)


def _left_multiply(batch: Sample, transform: Tensor) -> Sample:
    """intrinsics ← transform @ intrinsics (transform [3, 3] or [B, 3, 3])."""
    if "intrinsics" in batch:
        k = batch["intrinsics"]
        batch["intrinsics"] = transform.to(device=k.device, dtype=k.dtype) @ k
    return batch


class Compose:
    """Apply `transforms` to a sample in order."""
    def __init__(self, transforms: Sequence[Callable[[Sample], Sample]]) -> None:
        self.transforms = list(transforms)

    def __call__(self, sample: Sample) -> Sample:
        for t in self.transforms:
            sample = t(sample)
        return sample


class Resize:
    """Resize to ``size`` (H, W; an int is a square).

    The image is resampled bilinearly (antialiased when shrinking); depth and the valid mask
    with ``nearest-exact``: each output pixel takes the input pixel under its centre, the same
    centre the bilinear image and the new intrinsics use (output pixel j sits at input
    coordinate (j + 0.5)·W/W' − 0.5). The intrinsics become S·K with
    S = [[W'/W, 0, (W'/W − 1)/2], [0, H'/H, (H'/H − 1)/2], [0, 0, 1]].
    """

    def __init__(self, size: int | tuple[int, int]) -> None:
        self.size = check_size("size", size)

    @_batch_transform
    def __call__(self, batch: Sample) -> Sample:
        h, w = batch["image"].shape[-2:]
        new_h, new_w = self.size
        if (h, w) == (new_h, new_w):
            return batch
        out = dict(batch)
        out["image"] = F.interpolate(batch["image"], size=self.size, mode="bilinear", align_corners=False,
                                     antialias=True).clamp(0, 1)
        if "depth" in batch:
            out["depth"] = F.interpolate(batch["depth"], size=self.size, mode="nearest-exact")
        if "valid" in batch:
            out["valid"] = F.interpolate(batch["valid"].float(), size=self.size, mode="nearest-exact").bool()
        sx, sy = new_w / w, new_h / h
        scale = torch.tensor([[sx, 0.0, (sx - 1) / 2], [0.0, sy, (sy - 1) / 2], [0.0, 0.0, 1.0]],
                             dtype=torch.float64)
        return _left_multiply(out, scale)


def _crop(sample: Sample, top: int, left: int, h: int, w: int) -> Sample:
    """The same window of every sample; intrinsics shifted by (−left, −top)."""
    out = dict(sample)
    for key in _SPATIAL:
        if key in sample:
            out[key] = sample[key][..., top : top + h, left : left + w]
    if "intrinsics" in sample:
        k = sample["intrinsics"].clone()
        k[..., 0, :] -= left * k[..., 2, :]
        k[..., 1, :] -= top * k[..., 2, :]
        out["intrinsics"] = k
    return out


class CenterCrop:
    """Crop a sample (or batch) to `size` (an int or (height, width)) around its centre; depth, valid mask
    and intrinsics are cropped with the image. A crop larger than the image is a `ValueError`.
    """
    def __init__(self, size: int | tuple[int, int]) -> None:
        self.size = check_size("size", size)

    @_batch_transform
    def __call__(self, batch: Sample) -> Sample:
        h, w, ch, cw = self._fit(batch)
        return _crop(batch, (h - ch) // 2, (w - cw) // 2, ch, cw)

    def _fit(self, batch: Sample) -> tuple[int, int, int, int]:
        h, w = batch["image"].shape[-2:]
        ch, cw = self.size
        if ch > h or cw > w:
            raise ValueError(f"Crop {self.size} is larger than the image {(h, w)}")
        return h, w, ch, cw


class RandomCrop(CenterCrop):
    """A window of ``size`` at a random offset, drawn per sample."""

    def __init__(self, size: int | tuple[int, int], generator: torch.Generator | None = None) -> None:
        super().__init__(size)
        self.generator = generator

    @_batch_transform
    def __call__(self, batch: Sample) -> Sample:
        h, w, ch, cw = self._fit(batch)
        n, device = batch["image"].shape[0], batch["image"].device
        tops = _draw(torch.randint, (n,), self.generator, device, args=(0, h - ch + 1)).tolist()
        lefts = _draw(torch.randint, (n,), self.generator, device, args=(0, w - cw + 1)).tolist()
        crops = [_crop({k: batch[k][i] for k in _DIMS if k in batch}, t, l, ch, cw)
                 for i, (t, l) in enumerate(zip(tops, lefts, strict=True))]
        return {**batch, **{k: torch.stack([c[k] for c in crops]) for k in crops[0]}}


_MIRROR_X = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))


class RandomHorizontalFlip:
    """Mirror left–right with probability ``p``, per sample.

    A flipped sample's intrinsics become F·K·M with F: u ↦ W − 1 − u and M = diag(−1, 1, 1) (so
    cx ↦ W − 1 − cx and the skew changes sign); its pose, if any, becomes pose·diag(−1, 1, 1, 1),
    so every pixel still back-projects to the same world point.
    """

    def __init__(self, p: float = 0.5, generator: torch.Generator | None = None) -> None:
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0 <= p <= 1:
            raise ValueError(f"Invalid p: {p!r} (expected a probability in [0, 1])")
        self.p = float(p)
        self.generator = generator

    @_batch_transform
    def __call__(self, batch: Sample) -> Sample:
        image = batch["image"]
        flip = _draw(torch.rand, (image.shape[0],), self.generator, image.device) < self.p
        if not bool(flip.any()):
            return batch
        out = dict(batch)
        for key in _SPATIAL:
            if key in batch:
                out[key] = torch.where(flip.view(-1, 1, 1, 1), batch[key].flip(-1), batch[key])
        if "intrinsics" in batch:
            k = batch["intrinsics"]
            mirror_u = torch.tensor([[-1.0, 0.0, image.shape[-1] - 1], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                                    dtype=torch.float64, device=k.device)
            flipped = (mirror_u @ k.double() @ _MIRROR_X.to(k.device)).to(k.dtype)
            out["intrinsics"] = torch.where(flip.view(-1, 1, 1), flipped, k)
        if "pose" in batch:
            pose = batch["pose"]
            mirrored = pose.clone()
            mirrored[..., :, 0] = -pose[..., :, 0]
            out["pose"] = torch.where(flip.view(-1, 1, 1), mirrored, pose)
        return out


class ColorJitter:
    """Brightness, contrast and saturation jitter of the image only, per sample.

    Each factor is drawn uniformly from [max(0, 1 − spread), 1 + spread] for every sample, and
    applied in that order as torchvision does: brightness scales the image, contrast blends it
    with its own mean grey level, saturation with its own per-pixel grey (ITU-R 601 luma),
    clamping to [0, 1] after each. Statistics never mix across the samples of a batch.
    """

    def __init__(self, brightness: float = 0.2, contrast: float = 0.2, saturation: float = 0.2,
                 generator: torch.Generator | None = None) -> None:
        self.ranges = tuple(_check_spread(name, value) for name, value in
                            (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)))
        self.generator = generator

    @_batch_transform
    def __call__(self, batch: Sample) -> Sample:
        image = batch["image"]
        if not any(self.ranges):
            return batch
        if image.shape[1] != 3:
            raise ValueError(f"ColorJitter needs RGB images, got {image.shape[1]} channels")
        n = image.shape[0]
        brightness, contrast, saturation = (
            (1 + spread * (2 * _draw(torch.rand, (n,), self.generator, image.device) - 1)).clamp_min(0)
            .to(image.dtype).view(-1, 1, 1, 1) if spread else None
            for spread in self.ranges)
        weights = torch.tensor(_GREY, dtype=image.dtype, device=image.device).view(1, 3, 1, 1)
        if brightness is not None:
            image = (image * brightness).clamp(0, 1)
        if contrast is not None:
            mean = (image * weights).sum(1, keepdim=True).mean(dim=(2, 3), keepdim=True)
            image = torch.lerp(mean, image, contrast).clamp(0, 1)
        if saturation is not None:
            grey = (image * weights).sum(1, keepdim=True)
            image = torch.lerp(grey, image, saturation).clamp(0, 1)
        return {**batch, "image": image}


class DepthNoise:
    """Mild multiplicative depth noise, depth·(1 + std·N(0, 1)) per pixel, on valid pixels only
    (those in ``valid``, or with finite positive depth when there is no mask)."""

    def __init__(self, std: float = 0.01, generator: torch.Generator | None = None) -> None:
        self.std = _check_spread("std", std)
        self.generator = generator

    @_batch_transform
    def __call__(self, batch: Sample) -> Sample:
        if "depth" not in batch or not self.std:
            return batch
        depth = batch["depth"]
        valid = batch["valid"].bool() if "valid" in batch else torch.isfinite(depth) & (depth > 0)
        noise = 1 + self.std * _draw(torch.randn, tuple(depth.shape), self.generator, depth.device,
                                     dtype=depth.dtype)
        return {**batch, "depth": torch.where(valid, depth * noise, depth)}


class TaskAugmentation:
    """The supplement's task augmentation for ``FineGrainedTasks(augment=...)``, batch-aware.

    Takes a collated batch (or a single item) and applies, with randomness drawn per sample:
    a horizontal flip with probability ``flip_p`` (intrinsics and pose updated per sample),
    colour jitter (``brightness``, ``contrast``, ``saturation`` spreads; see `ColorJitter`)
    and multiplicative depth noise of std ``depth_noise`` on valid pixels. A zero turns that part
    off. Draws come from ``generator`` (the global RNG without one) in a fixed order: flips,
    then jitter factors, then noise.
    """

    def __init__(self, flip_p: float = 0.5, brightness: float = 0.2, contrast: float = 0.2,
                 saturation: float = 0.2, depth_noise: float = 0.01,
                 generator: torch.Generator | None = None) -> None:
        self.flip = RandomHorizontalFlip(flip_p, generator)
        self.jitter = ColorJitter(brightness, contrast, saturation, generator)
        self.noise = DepthNoise(depth_noise, generator)

    @_batch_transform
    def __call__(self, batch: Sample) -> Sample:
        for transform in (self.flip, self.jitter, self.noise):
            batch = transform(batch)
        return batch

    def __repr__(self) -> str:
        b, c, s = self.jitter.ranges
        return (f"TaskAugmentation(flip_p={self.flip.p}, brightness={b}, contrast={c}, saturation={s}, "
                f"depth_noise={self.noise.std})")
