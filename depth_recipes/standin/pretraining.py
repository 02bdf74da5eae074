"""Pretraining a timm classifier on the stand-in task, and its weights file (report in metadata)."""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from ..files import atomic_write
from ..seeds import generator_of
from .images import CLASSES, COLOURS, TEXTURES, heldout_set, render_batch
from .settings import GENERATOR_VERSION, StandinError, StandinSettings

__all__ = ["pretrain_standin", "read_standin_report"]

logger = logging.getLogger("depth_recipes.standin")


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
    g = generator_of("standin", "train", settings.seed, settings.size)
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
    _save_weights(model.state_dict(), out, report)
    logger.info(f"stand-in {settings.encoder}: held-out accuracy {report['accuracy']:.3f} (chance "
                f"{report['chance']:.3f}; shape {report['shape_accuracy']:.3f}, texture "
                f"{report['texture_accuracy']:.3f}, colour {report['colour_accuracy']:.3f}) in "
                f"{report['seconds']:.0f} s: {out}")
    return report


def _save_weights(state_dict: dict[str, Tensor], out: Path, report: dict) -> None:
    """``state_dict`` as safetensors with ``report`` in its metadata, written atomically."""
    from safetensors.torch import save_file

    def write(tmp: Path) -> None:
        save_file({k: v.detach().contiguous() for k, v in state_dict.items()}, tmp,
                  metadata={"format": "pt", "standin": json.dumps(report)})
        os.chmod(tmp, 0o644)  # a temporary file's 0600 would hide a shared cache from other users

    atomic_write(out, write)


def read_standin_report(path: str | os.PathLike) -> dict:
    """The report `pretrain_standin` stored in a stand-in weights file."""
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
