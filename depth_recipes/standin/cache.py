"""The stand-in cache: one weights file per encoder and settings, made once under a file lock."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from .pretraining import pretrain_standin, read_standin_report
from .settings import StandinError, StandinSettings

__all__ = ["STANDIN", "cache_dir", "standin_path", "make_standin", "resolve_pretrained_path"]

STANDIN = "standin"  # the model.pretrained_path value that means "the cached stand-in"
"""The `model.pretrained_path` value that means "the cached stand-in"."""
logger = logging.getLogger("depth_recipes.standin")


def cache_dir() -> Path:
    """``$DEPTH_RECIPES_CACHE/encoders``, by default ``~/.cache/depth_recipes/encoders``."""
    root = os.environ.get("DEPTH_RECIPES_CACHE") or Path.home() / ".cache" / "depth_recipes"
    return Path(root) / "encoders"


def standin_path(settings: StandinSettings) -> Path:
    """The cache file of these settings: ``{encoder}-standin-{settings hash}.safetensors``."""
    return cache_dir() / f"{settings.encoder}-standin-{settings.hash}.safetensors"


def make_standin(encoder: str, *, out: str | os.PathLike | None = None, **settings) -> Path:
    """The stand-in weights file for ``encoder``, trained on first use (keywords: StandinSettings).

    ``out`` is the file (default: `standin_path`). An existing file with the same
    settings is reused; one with other settings is an error. Safe when several processes ask
    at once: the first holds an exclusive lock on ``out + ".lock"`` while it trains, the others
    wait for it and then reuse its file.
    """
    import fcntl

    config = StandinSettings(encoder, **settings)
    path = Path(out) if out is not None else standin_path(config)
    if path.is_dir():
        raise StandinError(f"{path} is a folder, not a weights file: give a file such as "
                           f"{path / standin_path(config).name}")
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
