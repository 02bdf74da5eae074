"""An ImageNet stand-in: timm encoders pretrained here, on procedural 2D image classification.

The paper starts its depth networks from ImageNet-initialised encoders; our machines have no
model hub. This module makes a pretrained encoder locally instead, once, and caches it:

* the **images** are flat 2D compositions drawn by :func:`render_batch`: one large object (one
  of :data:`SHAPES`, filled with one of :data:`TEXTURES`, in a warm or cool colour, see
  :data:`COLOURS`) at a random position, rotation, scale and aspect ratio, over a smooth
  random background with up to four small clutter objects of any kind behind it;
* the **task** is to name the large object's shape × texture × colour: ``len(CLASSES)`` = 64
  classes;
* :func:`pretrain_standin` trains the full timm classifier on a fresh stream of such images
  (AdamW, warm-up + cosine) and scores it on a held-out set drawn from another stream;
  :func:`make_standin` caches the result as a safetensors file of the full timm model's
  ``state_dict`` (classifier included), which ``DepthNet(encoder, pretrained_path=...)``
  loads through timm's own loader for its ``features_only`` encoder;
* ``model.pretrained_path: standin`` names "the cached stand-in for model.encoder, made on
  first use": :func:`resolve_pretrained_path`.

Nothing here renders a room, a camera or a depth map, and nothing shares a seed or a generator
with :mod:`depth_recipes.data.synthetic`: the pretraining data and task are disjoint from every
train and test preset (docs/standin.md says more).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import os
import sys
import tempfile
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["StandinError", "SHAPES", "TEXTURES", "COLOURS", "CLASSES", "StandinSettings", "render_batch", "heldout_set",
           "pretrain_standin", "make_standin", "standin_path", "cache_dir", "read_standin_report",
           "resolve_pretrained_path", "STANDIN", "DEFAULTS", "add_pretrain_encoder_parser",
           "run_pretrain_encoder"]

SHAPES = ("disc", "square", "triangle", "hexagon", "star", "cross", "ring", "crescent")
TEXTURES = ("plain", "dots", "rings", "zigzag")
COLOURS = ("warm", "cool")
CLASSES = tuple(f"{s}/{t}/{c}" for s in SHAPES for t in TEXTURES for c in COLOURS)
STANDIN = "standin"  # the model.pretrained_path value that means "the cached stand-in"
# Part of every settings hash: bump it when the images or the training loop change, so that a
# cache made by older code is never taken for the new one.
GENERATOR_VERSION = 1
SUPERSAMPLE = 2  # drawn at 2× and area-downsampled: no texture finer than a pixel aliases
HUES = {"warm": (-0.06, 0.15), "cool": (0.45, 0.72)}  # hue ranges (turns) of the two colour classes
logger = logging.getLogger(__name__)


class StandinError(ValueError):
    """A bad setting or weights file; the message is one line that names it."""


@dataclass(frozen=True)
class StandinSettings:
    """Everything that decides a stand-in's weights (its cache file is named by their hash).

    Args:
        encoder: a timm model name (it is trained as a ``len(CLASSES)``-way classifier).
        size: the square image size in pixels.
        steps: optimizer steps (one fresh batch each); ``None``: :data:`DEFAULTS` of the
            encoder's family (ConvNeXts take half a ResNet-18's time per step, and get more).
        seed: the seed of the model's init and of the training images (the held-out images
            have their own stream and do not depend on it).
        batch_size, lr, weight_decay: AdamW's batch, peak learning rate (5 % linear warm-up,
            then cosine to zero; ``None``: :data:`DEFAULTS`) and decoupled weight decay.
        layer_scale_init: timm's ``ls_init_value`` for encoders with layer scale; ``None``:
            0.1 for ConvNeXts (timm's own 1e-6 starts every block switched off), not passed for
            other encoders.
        heldout: the number of held-out images the accuracy is measured on.
    """

    encoder: str
    size: int = 64
    steps: int | None = None
    seed: int = 0
    batch_size: int = 64
    lr: float | None = None
    weight_decay: float = 0.05
    layer_scale_init: float | None = None
    heldout: int = 1024

    def __post_init__(self) -> None:
        import timm

        if not timm.is_model(self.encoder.split(".")[0]):
            raise StandinError(f"Unknown encoder {self.encoder!r} (timm.list_models() lists all)")
        for key, value in DEFAULTS[_family(self.encoder)].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        if self.size < 32:  # five stride-2 stages need at least 32 pixels
            raise StandinError(f"Invalid size: {self.size} (at least 32)")
        if self.steps < 1:
            raise StandinError(f"Invalid steps: {self.steps}")
        if self.batch_size < 2:  # BatchNorm needs two samples
            raise StandinError(f"Invalid batch_size: {self.batch_size} (at least 2)")
        if not 0 < self.lr < math.inf:
            raise StandinError(f"Invalid lr: {self.lr}")
        if not 0 <= self.weight_decay < math.inf:
            raise StandinError(f"Invalid weight_decay: {self.weight_decay}")
        if self.layer_scale_init is not None and not 0 < self.layer_scale_init < math.inf:
            raise StandinError(f"Invalid layer_scale_init: {self.layer_scale_init}")
        if self.heldout < 1:
            raise StandinError(f"Invalid heldout: {self.heldout}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def hash(self) -> str:
        text = json.dumps({**self.to_dict(), "version": GENERATOR_VERSION}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def _family(encoder: str) -> str:
    from timm.models import model_entrypoint

    return "convnext" if model_entrypoint(encoder.split(".")[0]).__module__.endswith(".convnext") else "other"


# The settings left at None, per encoder family: about 5 minutes of one CPU thread at 64 × 64 for
# resnet18 and convnext_atto (docs/standin.md has the measurements).
DEFAULTS = {
    "convnext": {"steps": 600, "lr": 2e-3, "layer_scale_init": 0.1},
    "other": {"steps": 400, "lr": 2e-3},
}


# ---------------------------------------------------------------------------------------------
# The images


def _generator(*keys) -> torch.Generator:
    return torch.Generator().manual_seed(zlib.crc32("/".join(map(str, ("standin", *keys))).encode()))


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
    g = _generator("heldout", size)
    parts = [render_batch(min(256, n - start), size, g) for start in range(0, n, 256)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


# ---------------------------------------------------------------------------------------------
# Pretraining


def _create_classifier(settings: StandinSettings) -> torch.nn.Module:
    import timm

    kwargs = {} if settings.layer_scale_init is None else {"ls_init_value": settings.layer_scale_init}
    try:
        return timm.create_model(settings.encoder, num_classes=len(CLASSES), **kwargs)
    except TypeError as error:
        raise StandinError(f"Invalid layer_scale_init for {settings.encoder!r}: it has no layer scale "
                         f"({error})") from None


def _normaliser(model: torch.nn.Module) -> Callable[[Tensor], Tensor]:
    """The model's timm input normalisation, the one DepthNet applies before its encoder."""
    import timm

    config = timm.data.resolve_data_config({}, model=model)
    mean, std = torch.tensor(config["mean"]).view(1, 3, 1, 1), torch.tensor(config["std"]).view(1, 3, 1, 1)
    return lambda image: (image - mean) / std


@torch.no_grad()
def _accuracy(model: torch.nn.Module, normalise: Callable[[Tensor], Tensor], images: Tensor,
              labels: Tensor) -> dict[str, float]:
    """Accuracy over the classes and over each factor (shape, texture, colour) alone."""
    model.eval()
    predicted = torch.cat([model(normalise(images[i:i + 256])).argmax(1) for i in range(0, len(images), 256)])
    per_colour, per_shape = len(COLOURS), len(TEXTURES) * len(COLOURS)
    factors = {"shape": lambda c: c // per_shape, "texture": lambda c: c // per_colour % len(TEXTURES),
               "colour": lambda c: c % per_colour}
    result = {"accuracy": (predicted == labels).float().mean().item()}
    for name, factor in factors.items():
        result[f"{name}_accuracy"] = (factor(predicted) == factor(labels)).float().mean().item()
    return result


def pretrain_standin(settings: StandinSettings, out: str | os.PathLike) -> dict:
    """Train ``settings.encoder`` on the stand-in task and write its weights to ``out``.

    The file is a safetensors file of the full timm model's ``state_dict`` (classifier
    included), written atomically; its metadata ``"standin"`` holds the JSON report this returns:
    the settings, their hash, the held-out accuracy (over the 64 classes, and per factor), the
    chance level, the wall and CPU time (the process's: on a shared machine the wall time also
    counts other jobs) and the torch thread count. The global RNG is left as it was. Progress
    goes to the ``depth_recipes.standin`` logger (INFO), which ``depth-recipes`` prints.
    """
    out = Path(out)
    start, cpu_start = time.perf_counter(), time.process_time()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)
        model = _create_classifier(settings)
    normalise = _normaliser(model)
    decay = [p for p in model.parameters() if p.ndim > 1]
    no_decay = [p for p in model.parameters() if p.ndim <= 1]  # norms, biases, layer scales
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": settings.weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}], lr=settings.lr)
    warmup = max(1, round(0.05 * settings.steps))

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, settings.steps - warmup)))

    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    g = _generator("train", settings.seed, settings.size)
    model.train()
    running = None
    for step in range(settings.steps):
        images, labels = render_batch(settings.batch_size, settings.size, g)
        loss = F.cross_entropy(model(normalise(images)), labels, label_smoothing=0.1)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        if (step + 1) % 50 == 0:
            logger.info(f"stand-in {settings.encoder}: step {step + 1}/{settings.steps}, loss {running:.3f} "
                        f"({time.perf_counter() - start:.0f} s)")
    train_seconds = time.perf_counter() - start
    report = {"settings": settings.to_dict(), "hash": settings.hash, "version": GENERATOR_VERSION,
              "classes": len(CLASSES), "chance": 1 / len(CLASSES),
              **_accuracy(model, normalise, *heldout_set(settings.size, settings.heldout)),
              "train_loss": running, "train_seconds": round(train_seconds, 1),
              "seconds": round(time.perf_counter() - start, 1),
              "cpu_seconds": round(time.process_time() - cpu_start, 1), "threads": torch.get_num_threads()}
    _save_atomic(model.state_dict(), out, report)
    logger.info(f"stand-in {settings.encoder}: held-out accuracy {report['accuracy']:.3f} (chance "
                f"{report['chance']:.3f}; shape {report['shape_accuracy']:.3f}, texture "
                f"{report['texture_accuracy']:.3f}, colour {report['colour_accuracy']:.3f}) in "
                f"{report['seconds']:.0f} s: {out}")
    return report


def _save_atomic(state_dict: dict[str, Tensor], out: Path, report: dict) -> None:
    from safetensors.torch import save_file

    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file({k: v.detach().contiguous() for k, v in state_dict.items()}, tmp,
                  metadata={"format": "pt", "standin": json.dumps(report)})
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide a shared cache from other users
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_standin_report(path: str | os.PathLike) -> dict:
    """The report :func:`pretrain_standin` stored in a stand-in weights file."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Stand-in weights file not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except Exception as error:  # not a safetensors file
        raise StandinError(f"Not a safetensors file: {path} ({error})") from error
    if "standin" not in metadata:
        raise StandinError(f"Not a stand-in weights file (no 'standin' metadata): {path}")
    return json.loads(metadata["standin"])


# ---------------------------------------------------------------------------------------------
# The cache


def cache_dir() -> Path:
    """``$DEPTH_RECIPES_CACHE/encoders``, by default ``~/.cache/depth_recipes/encoders``."""
    root = os.environ.get("DEPTH_RECIPES_CACHE") or Path.home() / ".cache" / "depth_recipes"
    return Path(root) / "encoders"


def standin_path(settings: StandinSettings) -> Path:
    """The cache file of these settings: ``{encoder}-standin-{settings hash}.safetensors``."""
    return cache_dir() / f"{settings.encoder}-standin-{settings.hash}.safetensors"


def make_standin(encoder: str, *, out: str | os.PathLike | None = None, **settings) -> Path:
    """The stand-in weights file for ``encoder``, trained on first use (keywords: StandinSettings).

    ``out`` is the file (default: :func:`standin_path`). An existing file with the same
    settings is reused; one with other settings is an error. Safe when several processes ask
    at once: the first holds an exclusive lock on ``out + ".lock"`` while it trains, the others
    wait for it and then reuse its file.
    """
    import fcntl

    config = StandinSettings(encoder, **settings)
    path = Path(out) if out is not None else standin_path(config)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if training fails
        if path.exists():
            found = read_standin_report(path)
            if found.get("hash") != config.hash:
                raise StandinError(f"{path} holds a stand-in with other settings ({found.get('settings')}); "
                                 "remove it or choose another file")
            return path
        logger.info(f"stand-in {encoder}: training {path.name} (once; later calls reuse it)")
        pretrain_standin(config, path)
    return path


def resolve_pretrained_path(path: str | os.PathLike | None, encoder: str) -> str | None:
    """``model.pretrained_path`` as a file: ``"standin"`` is the cached stand-in of ``encoder``
    with the default settings (made on first use); ``None`` and any other path pass through."""
    if path is None:
        return None
    if str(path) == STANDIN:
        return str(make_standin(encoder))
    return str(path)


# ---------------------------------------------------------------------------------------------
# The command line: ``depth-recipes pretrain-encoder`` (registered in depth_recipes/cli.py)


def add_pretrain_encoder_parser(commands: argparse._SubParsersAction) -> None:
    """Add ``pretrain-encoder`` to the ``depth-recipes`` subcommands (an argparse subparsers object)."""
    defaults = argparse.Namespace(**{f.name: f.default for f in dataclasses.fields(StandinSettings)})
    command = commands.add_parser(
        "pretrain-encoder", help="make (or reuse) an ImageNet stand-in encoder: timm weights pretrained on "
        "procedural 2D shape/texture/colour classification (docs/standin.md); prints the weights path",
        epilog="use it as model.pretrained_path=FILE, or model.pretrained_path=standin for the cached default")
    command.add_argument("--encoder", required=True, help="a timm model name, e.g. resnet18 or convnext_atto")
    command.add_argument("--out", help=f"the weights file (default: the cache, {cache_dir()})")
    command.add_argument("--size", type=int, help=f"image size (default {defaults.size})")
    command.add_argument("--steps", type=int, help="optimizer steps (default: " + ", ".join(
        f"{d['steps']} for {'ConvNeXts' if family == 'convnext' else 'other encoders'}"
        for family, d in DEFAULTS.items()) + ")")
    command.add_argument("--seed", type=int, help=f"seed (default {defaults.seed})")


def run_pretrain_encoder(args: argparse.Namespace) -> None:
    """``depth-recipes pretrain-encoder``: progress and the accuracy on stderr, the path on stdout
    (a :class:`StandinError` is answered in one line by the command line)."""
    settings = {k: getattr(args, k) for k in ("size", "steps", "seed") if getattr(args, k) is not None}
    path = make_standin(args.encoder, out=args.out, **settings)
    report = read_standin_report(path)
    print(f"{path.name}: held-out accuracy {report['accuracy']:.3f} (chance {report['chance']:.3f})",
          file=sys.stderr)
    print(path)
