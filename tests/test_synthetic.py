"""The procedural RGB-D generator: contract, determinism, splits, exact geometry, cache."""

import pytest
import torch

from depth_recipes.data import create_dataset
from depth_recipes.data.synthetic import PRESETS, make_scene
from depth_recipes.geometry import backproject

SIZE = (24, 32)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_items_follow_the_dataset_contract(preset):
    ds = create_dataset(f"synthetic/{preset}", "test", size=SIZE, views_per_environment=2)
    it = ds[len(ds) - 1]
    assert it["image"].shape == (3, *SIZE) and it["image"].dtype == torch.float32
    assert 0 <= it["image"].min() and it["image"].max() <= 1
    assert it["depth"].shape == (1, *SIZE) and it["valid"].dtype == torch.bool
    assert torch.isfinite(it["depth"]).all() and (it["depth"][it["valid"]] > 0).all()
    assert it["intrinsics"].shape == (3, 3) and it["pose"].shape == (4, 4)
    assert it["name"].startswith(f"{preset}/env")


def test_deterministic_per_seed():
    a = create_dataset("synthetic/hm3d", "train", size=SIZE, environments=10)
    b = create_dataset("synthetic/hm3d", "train", size=SIZE, environments=10)
    c = create_dataset("synthetic/hm3d", "train", size=SIZE, environments=10, seed=1)
    assert torch.equal(a[5]["image"], b[5]["image"]) and torch.equal(a[5]["depth"], b[5]["depth"])
    assert not torch.equal(a[5]["image"], c[5]["image"])


def test_train_and_test_never_share_an_environment_and_variety_is_a_knob():
    for n in (2, 5, 40):
        train = create_dataset("synthetic/replica", "train", environments=n, views_per_environment=3)
        test = create_dataset("synthetic/replica", "test", environments=n, views_per_environment=3)
        assert not set(train.environment_ids) & set(test.environment_ids)
        assert len(train.environment_ids) + len(test.environment_ids) == n
        assert len(train) == 3 * len(train.environment_ids)
    assert len(create_dataset("synthetic/replica", "train").environment_ids) + \
        len(create_dataset("synthetic/replica", "test").environment_ids) == 18
    with pytest.raises(ValueError, match="test-only preset"):
        create_dataset("synthetic/va", "train")
    with pytest.raises(ValueError, match="Unknown synthetic preset"):
        from depth_recipes.data.synthetic import SyntheticDataset
        SyntheticDataset("kitchen")


@pytest.mark.parametrize("preset", ["replica", "hypersim", "va"])
def test_every_pixel_lies_on_a_room_face_or_a_furniture_face(preset):
    ds = create_dataset(f"synthetic/{preset}", "test", size=SIZE, views_per_environment=3)
    environment, view = ds.samples[4]
    it = ds[4]
    scene = make_scene(ds.preset, environment, ds.seed, preset)
    cam, _ = backproject(it["depth"], it["intrinsics"])
    world = cam @ it["pose"][:3, :3].T + it["pose"][:3, 3]
    room = torch.minimum(world, scene.size - world).abs().amin(dim=1)  # distance to the nearest room plane
    distance = room
    for lo, hi in zip(scene.box_lo, scene.box_hi):
        outside = torch.maximum(lo - world, world - hi).clamp(min=0).norm(dim=1)
        on_face = torch.minimum(world - lo, hi - world).abs().amin(dim=1)
        distance = torch.minimum(distance, torch.where(outside > 1e-3, outside, on_face))
    assert distance.max() < 1e-3 * it["depth"].max()


def test_nyu_preset_has_sensor_holes():
    it = create_dataset("synthetic/nyu", "test", size=(48, 64))[3]
    assert 0 < (~it["valid"]).sum() < it["valid"].numel() / 2


def test_cache_round_trip(tmp_path):
    fresh = create_dataset("synthetic/replica", "test", size=SIZE)
    cached = create_dataset("synthetic/replica", "test", size=SIZE, cache_dir=tmp_path)
    first = cached[7]
    assert len(list(tmp_path.rglob("*.pt"))) == 1 and not list(tmp_path.rglob("*.tmp"))
    again = cached[7]
    for key in ("image", "depth", "valid", "intrinsics", "pose"):
        assert torch.equal(first[key], again[key]) and torch.equal(first[key], fresh[7][key])


def test_batches_through_a_dataloader():
    ds = create_dataset("synthetic/hm3d", "train", size=SIZE, environments=4, views_per_environment=2)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    assert batch["image"].shape == (3, 3, *SIZE) and len(batch["name"]) == 3
