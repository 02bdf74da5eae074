"""Write a PNG grid of samples from each synthetic preset (image above, depth below).

    .venv/bin/python examples/synthetic_grid.py docs/synthetic_presets.png
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from PIL import Image

from depth_recipes.data.synthetic import PRESETS, SyntheticDataset


def colorize(depth: torch.Tensor, valid: torch.Tensor, far: float = 10.0) -> np.ndarray:
    """Near = bright yellow, far = dark blue; invalid pixels black."""
    x = (depth[0] / far).clamp(0, 1).numpy()
    rgb = np.stack([1 - x, 0.85 * (1 - x) ** 2 + 0.1, 0.3 + 0.5 * x], -1)
    rgb[~valid[0].numpy()] = 0
    return (rgb * 255).astype(np.uint8)


def main(path: str = "docs/synthetic_presets.png", per_preset: int = 4, size: int = 128) -> None:
    rows = []
    for preset in PRESETS:
        ds = SyntheticDataset(preset, "test", size=(size, size))
        picks = np.linspace(0, len(ds) - 1, per_preset).astype(int)
        items = [ds[int(i)] for i in picks]
        top = np.concatenate([(it["image"].permute(1, 2, 0).numpy() * 255).astype(np.uint8) for it in items], 1)
        bottom = np.concatenate([colorize(it["depth"], it["valid"]) for it in items], 1)
        rows.append(np.concatenate([top, bottom], 0))
    Image.fromarray(np.concatenate(rows, 0)).save(path)
    print(f"wrote {path}: rows {list(PRESETS)}, {per_preset} test views each")


if __name__ == "__main__":
    main(*sys.argv[1:2])
