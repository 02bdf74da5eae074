"""The procedural RGB-D generator: contract, determinism, splits, exact geometry, cache."""

import concurrent.futures
import threading
import warnings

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
    for lo, hi in zip(scene.box_lo, scene.box_hi, strict=True):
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


# --- the disk cache: bad files are rendered again, temporary names never collide ------------


def foreign_files(tmp_path):
    other = create_dataset("synthetic/replica", "test", size=(8, 8))[0]
    return {
        "empty": lambda p: p.write_bytes(b""),
        "garbage": lambda p: p.write_bytes(b"PK\x03\x04 not really a zip"),
        "truncated": lambda p: p.write_bytes(p.read_bytes()[:100]),
        "a tensor": lambda p: torch.save(torch.zeros(3), p),
        "another size": lambda p: torch.save(other, p),
        "another view": lambda p: torch.save(create_dataset("synthetic/replica", "test", size=SIZE)[8], p),
    }


@pytest.mark.parametrize("kind", ["empty", "garbage", "truncated", "a tensor", "another size", "another view"])
def test_a_bad_cache_file_is_rendered_again_with_a_warning_naming_it(tmp_path, kind):
    fresh = create_dataset("synthetic/replica", "test", size=SIZE)[7]
    cached = create_dataset("synthetic/replica", "test", size=SIZE, cache_dir=tmp_path)
    cached[7]
    (path,) = tmp_path.rglob("*.pt")
    foreign_files(tmp_path)[kind](path)
    with pytest.warns(RuntimeWarning, match=rf"{path.name}.*rendering it again"):
        again = cached[7]
    for key in ("image", "depth", "valid", "intrinsics", "pose"):
        assert torch.equal(again[key], fresh[key])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the file was rewritten: the next read is clean
        assert torch.equal(cached[7]["image"], fresh["image"])


def test_temporary_cache_files_are_unique_per_thread(tmp_path, monkeypatch):
    import depth_recipes.data.synthetic as synthetic

    ds = create_dataset("synthetic/replica", "test", size=SIZE, cache_dir=tmp_path)
    save, targets, barrier = torch.save, [], threading.Barrier(2, timeout=10)

    def save_in_step(obj, f, *args, **kwargs):
        targets.append(getattr(f, "name", f))
        barrier.wait()  # both threads hold their temporary file at once
        return save(obj, f, *args, **kwargs)

    monkeypatch.setattr(synthetic.torch, "save", save_in_step)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        items = list(pool.map(ds.__getitem__, [3, 3]))
    assert len(targets) == 2 and targets[0] != targets[1]
    assert torch.equal(items[0]["image"], items[1]["image"])
    assert not list(tmp_path.rglob("*.tmp")) and len(list(tmp_path.rglob("*.pt"))) == 1


def test_size_and_counts_are_checked():
    assert create_dataset("synthetic/replica", "test", size=16).size == (16, 16)  # an int: a square
    assert create_dataset("synthetic/replica", "test", size=[8, 12])[0]["image"].shape == (3, 8, 12)
    for size, error in (((0, 8), ValueError), ((-4, 8), ValueError), ((8.0, 8), TypeError), ((8,), TypeError),
                        ((8, 8, 3), TypeError), ("64", TypeError), (True, TypeError)):
        with pytest.raises(error, match="Invalid size"):
            create_dataset("synthetic/replica", "test", size=size)
    for kwargs in (dict(environments=4.0), dict(environments=True), dict(views_per_environment="3"),
                   dict(seed=0.5)):
        with pytest.raises(TypeError, match="expected an int"):
            create_dataset("synthetic/replica", "train", **kwargs)


@pytest.mark.parametrize("preset", ["hm3d", "nyu"])
def test_val_split_renders_other_rooms_than_test(preset):
    test = create_dataset(f"synthetic/{preset}", "test", size=SIZE, views_per_environment=2)
    val = create_dataset(f"synthetic/{preset}", "val", size=SIZE, views_per_environment=2)
    assert len(val) == len(test)
    assert not torch.equal(val[0]["depth"], test[0]["depth"])
    assert torch.equal(val[1]["image"], create_dataset(f"synthetic/{preset}", "val", size=SIZE,
                                                       views_per_environment=2)[1]["image"])  # deterministic
    with pytest.raises(ValueError, match="Invalid split: 'valid'"):
        create_dataset(f"synthetic/{preset}", "valid", size=SIZE)


def test_supersampling_averages_a_finer_render_and_keeps_the_view():
    plain = create_dataset("synthetic/replica", "train", size=SIZE, views_per_environment=2)
    fine = create_dataset("synthetic/replica", "train", size=(2 * SIZE[0], 2 * SIZE[1]), views_per_environment=2)
    smooth = create_dataset("synthetic/replica", "train", size=SIZE, views_per_environment=2, supersample=2)
    a, b = smooth[1], plain[1]
    assert torch.allclose(a["image"], torch.nn.functional.avg_pool2d(fine[1]["image"][None], 2)[0])
    for key in ("depth", "valid", "intrinsics", "pose"):
        assert torch.equal(a[key], b[key])
    assert not torch.equal(a["image"], b["image"])
    with pytest.raises(ValueError, match="Invalid supersample: 0"):
        create_dataset("synthetic/replica", "train", size=SIZE, supersample=0)
