"""The posed views a NeRF trains and is tested on: one environment of a synthetic preset.

``PRESET[:ENVIRONMENT]`` names a room of ``depth_recipes.data.synthetic`` (dataset seed 0, as
``create_dataset("synthetic/PRESET")`` renders it); without an environment it is the preset's
first *test* environment, one that no depth model trained on that preset's train split has
seen. Training views are the room's views 0 … N−1, test views the next M, so the two never
share a camera. Images are rendered at 2× and area-downsampled (a pixel integrates light;
point-sampled textures alias differently in every view, which no 3D scene can fit), depth at
the pixel centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..data import synthetic
from ..recipes.config import ConfigError

__all__ = ["SceneViews", "parse_scene", "load_views", "test_environments"]

SUPERSAMPLE = 2
BOX_PADDING = 0.05  # metres around the room: its walls lie inside the hash grid, not on its faces


@dataclass
class SceneViews:
    """The posed views of one scene (`load_views`): its name, its box [`low`, `high`] (the room, padded),
    and the training and test views (`render_view` items: image, depth, valid, intrinsics, pose).
    """
    name: str  # "replica:14"
    low: Tensor  # the scene box [3]: the room, padded
    high: Tensor
    train: list[dict]  # render_view items: image [3, H, W], depth [1, H, W], valid, intrinsics, pose
    test: list[dict]


def test_environments(preset: str) -> range:
    """The environments of ``preset``'s test split (those of ``create_dataset(..., "test")``)."""
    config = synthetic.PRESETS[preset]
    n_test = config.environments if config.test_only else max(1, round(config.environments * config.test_fraction))
    return range(config.environments - n_test, config.environments)


def parse_scene(spec: str) -> tuple[str, int]:
    """``"replica"`` or ``"replica:15"`` (``synthetic/`` may lead) to (preset, environment)."""
    text = spec.removeprefix("synthetic/")
    preset, _, environment = text.partition(":")
    if preset not in synthetic.PRESETS:
        raise ConfigError(f"Invalid scene: {spec!r} (valid presets: {', '.join(sorted(synthetic.PRESETS))}, "
                         "optionally :ENVIRONMENT)")
    total = synthetic.PRESETS[preset].environments
    if not environment:
        return preset, test_environments(preset)[0]
    if not environment.isdigit() or not 0 <= int(environment) < total:
        raise ConfigError(f"Invalid scene environment: {spec!r} ({preset} has environments 0 to {total - 1})")
    return preset, int(environment)


def load_views(spec: str, train_views: int, test_views: int, size: tuple[int, int]) -> SceneViews:
    """Render the views of the scene `spec` (`PRESET[:ENVIRONMENT]`, see the module) at `size` (H, W):
    `train_views` training views, then `test_views` test views.

    Raises:
        ConfigError: a view count is not a positive int, or `spec` is invalid.
    """
    for name, value in (("train views", train_views), ("test views", test_views)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"Invalid {name}: {value!r} (a positive int)")
    preset_name, environment = parse_scene(spec)
    preset = synthetic.PRESETS[preset_name]
    scene = synthetic.make_scene(preset, environment, 0, preset_name)
    h, w = size
    views = []
    for view in range(train_views + test_views):
        item = synthetic.render_view(scene, preset, environment, view, (h, w), 0, preset_name)
        fine = synthetic.render_view(scene, preset, environment, view, (h * SUPERSAMPLE, w * SUPERSAMPLE), 0,
                                     preset_name)
        item["image"] = torch.nn.functional.avg_pool2d(fine["image"][None], SUPERSAMPLE)[0]
        views.append(item)
    size_xyz = scene.size.float()
    return SceneViews(f"{preset_name}:{environment}", -BOX_PADDING * torch.ones(3), size_xyz + BOX_PADDING,
                      views[:train_views], views[train_views:])
