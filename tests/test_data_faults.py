"""Datasets under a hostile user: a folder of millimetre PNGs without depth_scale is refused
before anything trains, naming the option that fixes it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from depth_recipes.cli import main
from depth_recipes.data import create_dataset

from .tiny import TINY


def millimetre_folder(root, views=8, millimetres=2500):
    for i in range(views):
        (root / "rgb").mkdir(parents=True, exist_ok=True)
        (root / "depth").mkdir(parents=True, exist_ok=True)
        rgb = np.random.default_rng(i).integers(0, 256, (32, 32, 3), dtype=np.uint8)
        Image.fromarray(rgb).save(root / "rgb" / f"{i:03d}.png")
        Image.fromarray(np.full((32, 32), millimetres + i, np.uint16)).save(root / "depth" / f"{i:03d}.png")
    return root


def test_a_millimetre_folder_without_depth_scale_is_refused_before_training(tmp_path, capsys):
    root = millimetre_folder(tmp_path / "data")
    overrides = {**TINY, "data.train": "folder", "data.options": {"folder": {"root": str(root)}}}
    args = [f"{k}={json.dumps(v)}" for k, v in overrides.items()]
    assert main(["run", "supervised", "--out", str(tmp_path / "run"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the depth PNGs look like millimetres (000.png: median 2500 at depth_scale=1)" in err[0]
    assert "depth_scale: 0.001" in err[0]
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


@pytest.mark.parametrize("scale, median", [(0.001, 2.5), (1.0, 2500.0)])
def test_an_explicit_depth_scale_is_taken_as_given(tmp_path, scale, median):
    root = millimetre_folder(tmp_path / "data", views=1)
    depth = create_dataset("folder", "train", root=root, depth_scale=scale)[0]["depth"]
    assert float(depth.median()) == pytest.approx(median)


def test_metre_pngs_without_depth_scale_load(tmp_path):
    root = millimetre_folder(tmp_path / "data", views=1, millimetres=3)
    assert float(create_dataset("folder", "train", root=root)[0]["depth"].median()) == 3.0
