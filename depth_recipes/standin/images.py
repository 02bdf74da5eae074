"""The stand-in's images: one large textured, coloured shape over a smooth background and clutter,
labelled by its shape × texture × colour."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from ..seeds import generator_of

__all__ = ["SHAPES", "TEXTURES", "COLOURS", "CLASSES", "render_batch", "heldout_set"]

SHAPES = ("disc", "square", "triangle", "hexagon", "star", "cross", "ring", "crescent")
"""The object shapes of the stand-in images."""
TEXTURES = ("plain", "dots", "rings", "zigzag")
"""The fill textures of the stand-in images' objects."""
COLOURS = ("warm", "cool")
"""The colour families of the stand-in images' objects."""
CLASSES = tuple(f"{s}/{t}/{c}" for s in SHAPES for t in TEXTURES for c in COLOURS)
"""The classes, `shape/texture/colour`: every combination."""
SUPERSAMPLE = 2  # drawn at 2× and area-downsampled: no texture finer than a pixel aliases
HUES = {"warm": (-0.06, 0.15), "cool": (0.45, 0.72)}  # hue ranges (turns) of the two colour classes


def _hsv_to_rgb(h: Tensor, s: Tensor, v: Tensor) -> Tensor:
    """B hues (turns), saturations, values in [0, 1] → B × 3 RGB."""
    k = (torch.tensor([5.0, 3.0, 1.0]) + 6 * (h % 1.0)[:, None]) % 6
    return v[:, None] - v[:, None] * s[:, None] * torch.clamp(torch.minimum(k, 4 - k), 0, 1)


def _u(g: torch.Generator, low: float, high: float, n: int) -> Tensor:
    return low + (high - low) * torch.rand(n, generator=g)


# Membership of shape-local points (x, y), the shape's circumradius being 1.
def _inside(shape: int, x: Tensor, y: Tensor) -> Tensor:
    name = SHAPES[shape]
    r = torch.sqrt(x * x + y * y)
    if name == "disc":
        return r <= 1
    if name == "square":
        return torch.maximum(x.abs(), y.abs()) <= 0.7
    if name == "triangle":  # apothem 0.5: outward normals at 90°, 210°, 330°
        normals = [(math.cos(a), math.sin(a)) for a in (math.pi / 2, 7 * math.pi / 6, 11 * math.pi / 6)]
        return torch.stack([x * nx + y * ny for nx, ny in normals]).amax(0) <= 0.5
    if name == "hexagon":
        normals = [(math.cos(a), math.sin(a)) for a in (0.0, math.pi / 3, 2 * math.pi / 3)]
        return torch.stack([(x * nx + y * ny).abs() for nx, ny in normals]).amax(0) <= 0.866
    if name == "star":  # five points, inner radius 0.4
        return r <= 0.4 + 0.6 * torch.relu(torch.cos(5 * torch.atan2(y, x))) ** 2
    if name == "cross":
        return ((x.abs() <= 0.3) & (y.abs() <= 0.95)) | ((y.abs() <= 0.3) & (x.abs() <= 0.95))
    if name == "ring":
        return (r <= 1) & (r >= 0.55)
    if name == "crescent":
        return (r <= 1) & ((x - 0.45) ** 2 + y * y >= 0.8**2)
    raise AssertionError(name)


# Texture weight in [0, 1] at rotated, unscaled points (u, v): k is the angular frequency and
# phase a random offset, both B × 1 × 1. Soft (sigmoid) edges keep them band-limited.
def _texture(texture: int, u: Tensor, v: Tensor, k: Tensor, phase: Tensor) -> Tensor:
    name = TEXTURES[texture]
    if name == "plain":
        return torch.zeros_like(u)
    if name == "dots":
        return torch.sigmoid(4 * (torch.cos(k * u + phase) + torch.cos(k * v + 2 * phase) - 1.0))
    if name == "rings":
        return torch.sigmoid(4 * torch.cos(k * torch.sqrt(u * u + v * v) + phase))
    if name == "zigzag":
        tri = 2 * (torch.frac(k * u / (2 * math.pi) + 10.0) - 0.5).abs()  # a triangle wave in [0, 1]
        return torch.sigmoid(4 * torch.cos(k * v + 3.0 * tri + phase))
    raise AssertionError(name)


def _object(x: Tensor, y: Tensor, g: torch.Generator, *, shape: Tensor, texture: Tensor, rgb: Tensor,
            radius: Tensor, centre: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """One object per image at points ``x``, ``y`` (B × h × w, or 1 × h × w for all images):
    its mask (B × h × w) and colour (B × 3 × h × w)."""
    b = len(shape)
    angle = _u(g, 0, 2 * math.pi, b)[:, None, None]
    aspect = torch.exp(_u(g, -0.2, 0.2, b))[:, None, None]
    period = _u(g, 3.5, 8.0, b) * 2 / size  # 3.5 to 8 output pixels, in image units ([-1, 1])
    k = (2 * math.pi / period)[:, None, None]
    phase = _u(g, 0, 2 * math.pi, b)[:, None, None]
    dx, dy = x - centre[:, 0, None, None], y - centre[:, 1, None, None]
    cos, sin = torch.cos(angle), torch.sin(angle)
    u, v = cos * dx + sin * dy, cos * dy - sin * dx
    scale = radius[:, None, None]
    su, sv = u / (scale * aspect), v * aspect / scale
    mask = torch.zeros_like(u, dtype=torch.bool)
    weight = torch.zeros_like(u)
    for s in range(len(SHAPES)):
        idx = (shape == s).nonzero().flatten()
        if len(idx):
            mask[idx] = _inside(s, su[idx], sv[idx])
    for t in range(1, len(TEXTURES)):
        idx = (texture == t).nonzero().flatten()
        if len(idx):
            weight[idx] = _texture(t, u[idx], v[idx], k[idx], phase[idx])
    # The texture darkens the object's colour to 30 %: a luminance pattern, the hue kept.
    return mask, rgb[:, :, None, None] * (1 - 0.7 * weight[:, None])


CLUTTER = 4  # at most this many clutter objects per image
CLUTTER_RADIUS = (0.1, 0.2)
TARGET_RADIUS = (0.3, 0.6)


def render_batch(batch_size: int, size: int, generator: torch.Generator, *,
                 with_masks: bool = False) -> tuple[Tensor, ...]:
    """``batch_size`` images (B × 3 × size × size, in [0, 1]) and their class indices into CLASSES;
    ``with_masks``: also the large object's pixel coverage (B × size × size, in [0, 1]).

    Each image: a smooth low-saturation background, up to four small clutter objects (radius
    0.1–0.2 of the half-width, any shape, texture and hue), and on top the large object that
    the label names (radius 0.3–0.6, mostly inside the frame, a warm or cool saturated colour).
    """
    if batch_size < 1:
        raise ValueError(f"Invalid batch_size: {batch_size}")
    if size < 8:
        raise ValueError(f"Invalid size: {size}")
    g, b, hi = generator, batch_size, size * SUPERSAMPLE
    pixel = 2 / hi  # image units ([-1, 1]) per drawn pixel

    # Clutter is drawn on patches around each object (it is small), on a canvas padded so that
    # no patch leaves it; the padding is cropped off after.
    patch = 2 * math.ceil(CLUTTER_RADIUS[1] * math.exp(0.2) / pixel) + 2
    pad = patch // 2 + 1
    full = hi + 2 * pad
    corners = _hsv_to_rgb(_u(g, 0, 1, b * 9), _u(g, 0, 0.35, b * 9), _u(g, 0.2, 0.9, b * 9))
    # Bilinear between a 3 × 3 grid of colours, as two small matrix products (faster than F.interpolate).
    ramp = torch.clamp(1 - (torch.linspace(0, 2, full)[:, None] - torch.arange(3.0)).abs(), min=0)  # full × 3
    canvas = (ramp @ corners.view(b, 3, 3, 3).permute(0, 3, 1, 2) @ ramp.T).reshape(b, 3, full * full)
    clutter = torch.randint(0, CLUTTER + 1, (b,), generator=g)
    offsets = torch.arange(patch)
    for i in range(CLUTTER):
        centre = _u(g, -0.9, 0.9, 2 * b).view(b, 2)
        # The patch's first drawn pixel, per image (column from x, row from y), on the padded canvas.
        first = torch.floor((centre + 1) / pixel).long() - patch // 2 + pad
        cols, rows = first[:, 0, None] + offsets, first[:, 1, None] + offsets  # B × patch
        x = (-1 + (cols - pad + 0.5) * pixel)[:, None, :].expand(b, patch, patch)
        y = (-1 + (rows - pad + 0.5) * pixel)[:, :, None].expand(b, patch, patch)
        mask, colour = _object(x, y, g, shape=torch.randint(0, len(SHAPES), (b,), generator=g),
                               texture=torch.randint(0, len(TEXTURES), (b,), generator=g),
                               rgb=_hsv_to_rgb(_u(g, 0, 1, b), _u(g, 0.3, 1.0, b), _u(g, 0.3, 1.0, b)),
                               radius=_u(g, *CLUTTER_RADIUS, b), centre=centre, size=size)
        index = (rows[:, :, None] * full + cols[:, None, :]).view(b, 1, -1).expand(b, 3, -1)
        under = canvas.gather(2, index)
        paint = (mask & (clutter > i)[:, None, None]).view(b, 1, -1)
        canvas.scatter_(2, index, torch.where(paint, colour.reshape(b, 3, -1), under))
    canvas = canvas.view(b, 3, full, full)[:, :, pad:pad + hi, pad:pad + hi]

    label = torch.randint(0, len(CLASSES), (b,), generator=g)
    shape, texture, colour = label // (len(TEXTURES) * len(COLOURS)), label // len(COLOURS) % len(TEXTURES), \
        label % len(COLOURS)
    low = torch.tensor([HUES[c][0] for c in COLOURS])[colour]
    high = torch.tensor([HUES[c][1] for c in COLOURS])[colour]
    hue = low + (high - low) * torch.rand(b, generator=g)
    radius = _u(g, *TARGET_RADIUS, b)
    centre = (2 * torch.rand(b, 2, generator=g) - 1) * (1 - 0.8 * radius)[:, None]
    line = torch.linspace(-1 + pixel / 2, 1 - pixel / 2, hi)
    y, x = torch.meshgrid(line, line, indexing="ij")
    mask, rgb = _object(x[None], y[None], g, shape=shape, texture=texture,
                        rgb=_hsv_to_rgb(hue, _u(g, 0.55, 1.0, b), _u(g, 0.6, 1.0, b)), radius=radius,
                        centre=centre, size=size)
    image = F.avg_pool2d(torch.where(mask[:, None], rgb, canvas), SUPERSAMPLE)
    image = (image + 0.02 * torch.randn(image.shape, generator=g)).clamp(0, 1)  # a little sensor noise
    if with_masks:
        return image, label, F.avg_pool2d(mask[:, None].float(), SUPERSAMPLE)[:, 0]
    return image, label


def heldout_set(size: int, n: int = 1024) -> tuple[Tensor, Tensor]:
    """The held-out images and labels: a stream of their own, the same for every seed and encoder."""
    g = generator_of("standin", "heldout", size)
    parts = [render_batch(min(256, n - start), size, g) for start in range(0, n, 256)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
