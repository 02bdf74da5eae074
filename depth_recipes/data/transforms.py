"""Transforms on dataset items that keep image, depth, valid mask and intrinsics aligned.

An item is a dict with ``image`` (3 × H × W), ``depth`` (1 × H × W), ``valid`` (1 × H × W bool)
and ``intrinsics`` (3 × 3, pixels, pixel centres at integer coordinates).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

__all__ = ["Compose", "Resize", "CenterCrop", "RandomCrop", "RandomHorizontalFlip", "ColorJitter",
           "DepthNoise"]

Item = dict


class Compose:
    def __init__(self, transforms: Sequence[Callable[[Item], Item]]) -> None:
        self.transforms = list(transforms)

    def __call__(self, item: Item) -> Item:
        for t in self.transforms:
            item = t(item)
        return item


class Resize:
    """Image bilinear (antialiased), depth and mask nearest; intrinsics scaled."""

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = tuple(size)

    def __call__(self, item: Item) -> Item:
        h, w = item["image"].shape[-2:]
        new_h, new_w = self.size
        if (h, w) == (new_h, new_w):
            return item
        out = dict(item)
        out["image"] = F.interpolate(item["image"][None], size=self.size, mode="bilinear",
                                     align_corners=False, antialias=True)[0].clamp(0, 1)
        out["depth"] = F.interpolate(item["depth"][None], size=self.size, mode="nearest")[0]
        out["valid"] = F.interpolate(item["valid"][None].float(), size=self.size, mode="nearest")[0].bool()
        k = item["intrinsics"].clone()
        sx, sy = new_w / w, new_h / h
        k[0, 0] *= sx
        k[1, 1] *= sy
        k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
        k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
        out["intrinsics"] = k
        return out


def _crop(item: Item, top: int, left: int, h: int, w: int) -> Item:
    out = dict(item)
    for key in ("image", "depth", "valid"):
        out[key] = item[key][..., top : top + h, left : left + w]
    k = item["intrinsics"].clone()
    k[0, 2] -= left
    k[1, 2] -= top
    out["intrinsics"] = k
    return out


class CenterCrop:
    def __init__(self, size: tuple[int, int]) -> None:
        self.size = tuple(size)

    def __call__(self, item: Item) -> Item:
        h, w, ch, cw = self._fit(item)
        return _crop(item, (h - ch) // 2, (w - cw) // 2, ch, cw)

    def _fit(self, item: Item) -> tuple[int, int, int, int]:
        h, w = item["image"].shape[-2:]
        ch, cw = self.size
        if ch > h or cw > w:
            raise ValueError(f"Crop {self.size} is larger than the image {(h, w)}")
        return h, w, ch, cw


class RandomCrop(CenterCrop):
    def __init__(self, size: tuple[int, int], generator: torch.Generator | None = None) -> None:
        super().__init__(size)
        self.generator = generator

    def __call__(self, item: Item) -> Item:
        h, w, ch, cw = self._fit(item)
        top = int(torch.randint(0, h - ch + 1, (), generator=self.generator))
        left = int(torch.randint(0, w - cw + 1, (), generator=self.generator))
        return _crop(item, top, left, ch, cw)


class RandomHorizontalFlip:
    def __init__(self, p: float = 0.5, generator: torch.Generator | None = None) -> None:
        self.p = p
        self.generator = generator

    def __call__(self, item: Item) -> Item:
        if float(torch.rand((), generator=self.generator)) >= self.p:
            return item
        out = dict(item)
        for key in ("image", "depth", "valid"):
            out[key] = item[key].flip(-1)
        k = item["intrinsics"].clone()
        k[0, 2] = item["image"].shape[-1] - 1 - k[0, 2]
        out["intrinsics"] = k
        return out


class ColorJitter:
    """Brightness, contrast and saturation jitter of the image only (depth is unchanged)."""

    def __init__(self, brightness: float = 0.2, contrast: float = 0.2, saturation: float = 0.2,
                 generator: torch.Generator | None = None) -> None:
        self.ranges = (brightness, contrast, saturation)
        self.generator = generator

    def _factor(self, spread: float) -> float:
        return 1.0 + spread * (2 * float(torch.rand((), generator=self.generator)) - 1)

    def __call__(self, item: Item) -> Item:
        b, c, s = (self._factor(r) for r in self.ranges)
        img = item["image"] * b
        mean = img.mean()
        img = (img - mean) * c + mean
        grey = img.mean(0, keepdim=True)
        img = (img - grey) * s + grey
        return {**item, "image": img.clamp(0, 1)}


class DepthNoise:
    """Mild multiplicative depth noise (the supplement's task augmentation), on valid pixels."""

    def __init__(self, std: float = 0.01, generator: torch.Generator | None = None) -> None:
        self.std = std
        self.generator = generator

    def __call__(self, item: Item) -> Item:
        noise = 1 + self.std * torch.randn(item["depth"].shape, generator=self.generator)
        return {**item, "depth": torch.where(item["valid"], item["depth"] * noise, item["depth"])}
