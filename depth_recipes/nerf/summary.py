"""Paired comparisons of variants over several NeRF folders (scenes × seeds).

Each folder is one pair (or more) of variants trained on the same views, rays and
initialisation, so differences are taken within a folder and summarised over folders: the mean
difference and a percentile bootstrap interval over the folders (resampled with replacement).
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Sequence
from pathlib import Path

import torch

__all__ = ["load_results", "paired_difference"]


def load_results(folders: Sequence[str | os.PathLike]) -> dict[str, dict[str, dict]]:
    """``{folder name: results.json}`` of NeRF folders (a missing file is an error naming it)."""
    loaded = {}
    for folder in folders:
        path = Path(folder) / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"No NeRF results at {path}")
        loaded[Path(folder).name] = _read_results(path)
    return loaded


def _read_results(path: Path) -> dict[str, dict]:
    """A NeRF folder's results.json as run_nerf writes it (variant → its metrics, strict JSON, numbers
    finite or null), else DamagedFileError naming the file and the field."""
    from ..training.run_folder import check_fields
    from .experiment import _read_json

    results = _read_json(path)
    for variant, metrics in results.items():
        check_fields(metrics, f"{path}: {variant}", {})
    return results


def paired_difference(results: dict[str, dict[str, dict]], baseline: str, treated: str, metric: str, *,
                      resamples: int = 10_000, confidence: float = 0.95, seed: int = 0) -> dict[str, float]:
    """``treated − baseline`` of ``metric`` per folder: mean, bootstrap interval, wins, count.

    ``wins`` counts folders where the treated variant is better (higher PSNR/SSIM, lower errors).
    """
    if not 0 < confidence < 1:
        raise ValueError(f"Invalid confidence: {confidence}")
    pairs = [r for r in results.values() if baseline in r and treated in r]
    if not pairs:
        raise ValueError(f"No folder holds both {baseline!r} and {treated!r}")
    diffs = torch.tensor([r[treated][metric] - r[baseline][metric] for r in pairs], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    picks = torch.randint(0, len(diffs), (resamples, len(diffs)), generator=g)
    means = diffs[picks].mean(1)
    tail = (1 - confidence) / 2
    low, high = torch.quantile(means, torch.tensor([tail, 1 - tail], dtype=torch.float64)).tolist()
    higher_is_better = metric in ("psnr", "ssim")
    wins = int(((diffs > 0) if higher_is_better else (diffs < 0)).sum())
    return {"mean": float(diffs.mean()), "low": low, "high": high, "wins": wins, "n": len(diffs),
            "std": statistics.stdev(diffs.tolist()) if len(diffs) > 1 else 0.0}
