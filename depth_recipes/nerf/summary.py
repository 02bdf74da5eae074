"""Paired comparisons of variants over several NeRF folders (scenes × seeds).

Each folder is one pair (or more) of variants trained on the same views, rays and
initialisation, so differences are taken within a folder and summarised over folders: the mean
difference and its paired Student-t interval over the folders (`depth_recipes.stats`, the interval
the t-test's p belongs to).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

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
    """``treated − baseline`` of ``metric`` per folder: mean, paired-t interval (``low``, ``high``),
    the paired t-test's and the sign-flip test's p (``p_t``, ``p_perm``; None where undefined),
    wins, count and spread. ``resamples`` and ``seed``: the sign-flip test's sample above 16 folders.

    ``wins`` counts folders where the treated variant is better (higher PSNR/SSIM, lower errors).
    """
    from ..stats import paired_comparison

    pairs = [r for r in results.values() if baseline in r and treated in r]
    if not pairs:
        raise ValueError(f"No folder holds both {baseline!r} and {treated!r}")
    comparison = paired_comparison([r[treated][metric] for r in pairs], [r[baseline][metric] for r in pairs],
                                   confidence=confidence, resamples=resamples, seed=seed)
    diffs = [r[treated][metric] - r[baseline][metric] for r in pairs]
    higher_is_better = metric in ("psnr", "ssim")
    wins = sum(1 for d in diffs if (d > 0 if higher_is_better else d < 0))
    return {"mean": comparison.mean_diff, "low": comparison.ci_low, "high": comparison.ci_high,
            "p_t": comparison.p_t, "p_perm": comparison.p_perm, "wins": wins, "n": comparison.n,
            "std": comparison.spread}
