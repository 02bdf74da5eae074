"""Transforms keep image, depth, valid mask and intrinsics aligned (checked by back-projection)."""

import torch
from hypothesis import given
from hypothesis import strategies as st

from depth_recipes.data.transforms import (
    CenterCrop,
    ColorJitter,
    Compose,
    DepthNoise,
    RandomCrop,
    RandomHorizontalFlip,
    Resize,
)
from depth_recipes.geometry import backproject


def item(h=8, w=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"image": torch.rand(3, h, w, generator=g), "depth": torch.rand(1, h, w, generator=g) + 1,
            "valid": torch.rand(1, h, w, generator=g) > 0.2, "name": "x",
            "intrinsics": torch.tensor([[7.0, 0, 4.2], [0, 6.0, 3.1], [0, 0, 1]])}


def points_by_pixel(it):
    pts, _ = backproject(it["depth"], it["intrinsics"], valid=torch.ones_like(it["valid"]))
    return pts.reshape(*it["depth"].shape[-2:], 3)


@given(top=st.integers(0, 3), left=st.integers(0, 4), seed=st.integers(0, 50))
def test_crop_keeps_every_pixel_on_its_3d_point(top, left, seed):
    it = item(seed=seed)
    from depth_recipes.data.transforms import _crop

    out = _crop(it, top, left, 5, 6)
    torch.testing.assert_close(points_by_pixel(out), points_by_pixel(it)[top:top + 5, left:left + 6])
    assert torch.equal(out["valid"], it["valid"][..., top:top + 5, left:left + 6])
    assert torch.equal(out["image"], it["image"][..., top:top + 5, left:left + 6])


def test_flip_mirrors_the_scene():
    it = item()
    out = RandomHorizontalFlip(p=1.0)(it)
    mirrored = points_by_pixel(it).flip(1) * torch.tensor([-1.0, 1.0, 1.0])
    torch.testing.assert_close(points_by_pixel(out), mirrored)
    assert RandomHorizontalFlip(p=0.0)(it) is it


def test_resize_scales_intrinsics_with_pixel_centres():
    it = item(8, 10)
    out = Resize((4, 5))(it)
    k = out["intrinsics"]
    assert out["image"].shape == (3, 4, 5) and out["depth"].shape == (1, 4, 5) and out["valid"].dtype == torch.bool
    # A 3D point projecting to (u, v) before projects to ((u + 0.5)/2 − 0.5, (v + 0.5)/2 − 0.5) after.
    p = torch.tensor([0.3, -0.2, 2.0])
    before = it["intrinsics"] @ p
    after = k @ p
    torch.testing.assert_close(after[:2] / after[2], (before[:2] / before[2] + 0.5) / 2 - 0.5)


def test_random_transforms_are_reproducible_and_shape_preserving():
    pipeline = lambda g: Compose([RandomCrop((6, 6), generator=g), RandomHorizontalFlip(generator=g),  # noqa: E731
                                  ColorJitter(generator=g), DepthNoise(0.01, generator=g)])
    a = pipeline(torch.Generator().manual_seed(1))(item())
    b = pipeline(torch.Generator().manual_seed(1))(item())
    for key in ("image", "depth", "valid", "intrinsics"):
        assert torch.equal(a[key], b[key])
    assert a["image"].min() >= 0 and a["image"].max() <= 1
    assert CenterCrop((6, 6))(item())["image"].shape == (3, 6, 6)


def test_crops_larger_than_the_image_are_refused():
    import pytest

    for crop in (CenterCrop((9, 6)), RandomCrop((8, 11))):
        with pytest.raises(ValueError, match="larger than the image"):
            crop(item(8, 10))
