"""Transforms keep image, depth, valid mask and intrinsics aligned (checked by back-projection)."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from depth_recipes.data import create_dataset
from depth_recipes.data.transforms import (
    CenterCrop,
    ColorJitter,
    Compose,
    DepthNoise,
    RandomCrop,
    RandomHorizontalFlip,
    Resize,
    TaskAugmentation,
)
from depth_recipes.geometry import backproject
from reptile_opt import FineGrainedTasks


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
    for crop in (CenterCrop((9, 6)), RandomCrop((8, 11))):
        with pytest.raises(ValueError, match="larger than the image"):
            crop(item(8, 10))


# --- batches: what FineGrainedTasks(augment=...) hands over ---------------------------------


def batch_of(n=6, h=8, w=10):
    items = [item(h, w, seed=i) for i in range(n)]
    for i, it in enumerate(items):  # every sample its own camera
        it["intrinsics"] = torch.tensor([[7.0 + i, 0.3 * i, 2.0 + i], [0, 6.0, 3.1 - 0.2 * i], [0, 0, 1]])
        it["pose"] = torch.eye(4)
        it["pose"][:3, 3] = torch.tensor([0.1 * i, 0.0, 1.0])
    return torch.utils.data.default_collate(items), items


def world_points_by_pixel(it):
    cam = points_by_pixel_skew(it)
    pose = it["pose"].double()
    return cam @ pose[:3, :3].T + pose[:3, 3]


def points_by_pixel_skew(it):
    """Camera points of every pixel through the full inverse of K (skew included)."""
    h, w = it["depth"].shape[-2:]
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                          indexing="ij")
    rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(it["intrinsics"].double()).T
    return rays * it["depth"].double().reshape(h, w, 1)


def sample(b, i):
    return {k: v[i] for k, v in b.items() if k != "name"}


def test_flip_on_a_batch_uses_each_samples_own_camera():
    b, items = batch_of()
    out = RandomHorizontalFlip(p=0.5, generator=torch.Generator().manual_seed(1))(b)
    flipped = [not torch.equal(out["image"][i], b["image"][i]) for i in range(len(items))]
    assert any(flipped) and not all(flipped)
    for i, it in enumerate(items):
        o = sample(out, i)
        if flipped[i]:
            assert torch.equal(o["image"], it["image"].flip(-1)) and torch.equal(o["valid"], it["valid"].flip(-1))
            assert o["intrinsics"][0, 2].item() == pytest.approx(10 - 1 - it["intrinsics"][0, 2].item())
            mirrored = points_by_pixel_skew(it).flip(1) * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
            torch.testing.assert_close(points_by_pixel_skew(o), mirrored)
        else:
            for key in ("image", "depth", "valid", "intrinsics", "pose"):
                assert torch.equal(o[key], it[key])
        # the pose follows the mirror: every pixel still lands on the same world point
        torch.testing.assert_close(world_points_by_pixel(o),
                                   world_points_by_pixel(it).flip(1) if flipped[i] else world_points_by_pixel(it))
    assert out["name"] == b["name"]


def test_colour_jitter_on_a_batch_draws_per_sample_and_never_mixes_samples():
    b, _ = batch_of()
    jitter = lambda: ColorJitter(0.3, 0.3, 0.3, generator=torch.Generator().manual_seed(0))  # noqa: E731
    out = jitter()(b)
    other = dict(b, image=b["image"].clone())
    other["image"][1:] = torch.rand(5, 3, 8, 10)  # change every other sample
    assert torch.equal(jitter()(other)["image"][0], out["image"][0])  # sample 0's statistics are its own
    ratios = ColorJitter(0.5, 0, 0, generator=torch.Generator().manual_seed(0))(
        dict(b, image=torch.full((6, 3, 8, 10), 0.5)))["image"][:, 0, 0, 0]
    assert len(set(ratios.tolist())) == 6  # one brightness factor per sample


def test_random_crop_on_a_batch_draws_an_offset_per_sample():
    b, items = batch_of()
    out = RandomCrop((5, 6), generator=torch.Generator().manual_seed(0))(b)
    offsets = set()
    for i, it in enumerate(items):
        o = sample(out, i)
        left = round(float(it["intrinsics"][0, 2] - o["intrinsics"][0, 2]))
        top = round(float(it["intrinsics"][1, 2] - o["intrinsics"][1, 2]))
        offsets.add((top, left))
        assert torch.equal(o["image"], it["image"][:, top:top + 5, left:left + 6])
        torch.testing.assert_close(points_by_pixel_skew(o), points_by_pixel_skew(it)[top:top + 5, left:left + 6])
    assert len(offsets) > 1


def test_deterministic_transforms_on_a_batch_equal_them_per_item():
    b, items = batch_of()
    for transform in (Resize((4, 5)), Resize((13, 7)), CenterCrop((6, 6))):
        out = transform(b)
        for i, it in enumerate(items):
            expected = transform(it)
            for key in ("image", "depth", "valid", "intrinsics", "pose"):
                torch.testing.assert_close(out[key][i], expected[key])


def test_task_augmentation_on_batches_and_items():
    b, items = batch_of()
    before = {k: v.clone() for k, v in b.items() if torch.is_tensor(v)}
    augment = TaskAugmentation(generator=torch.Generator().manual_seed(0))
    out = augment(b)
    for k, v in before.items():
        assert torch.equal(b[k], v)  # the batch is served again at the next inner step: untouched
    assert out["image"].shape == b["image"].shape and out["intrinsics"].shape == (6, 3, 3)
    cx = out["intrinsics"][:, 0, 2]
    own = b["intrinsics"][:, 0, 2]
    assert torch.all((cx == own) | (cx == 9 - own))
    flipped = (cx != own).view(-1, 1, 1, 1)
    noise_free = torch.where(flipped, b["depth"].flip(-1), b["depth"])
    valid = out["valid"]
    assert torch.equal(valid, torch.where(flipped, b["valid"].flip(-1), b["valid"]))
    assert 0 < (out["depth"][valid] / noise_free[valid] - 1).abs().max() < 0.1  # mild, multiplicative
    assert torch.equal(out["depth"][~valid], noise_free[~valid])  # invalid pixels untouched
    assert 0 <= out["image"].min() and out["image"].max() <= 1
    # a single item is a batch of one
    one = TaskAugmentation(generator=torch.Generator().manual_seed(5))(items[2])
    of_batch = TaskAugmentation(generator=torch.Generator().manual_seed(5))(
        torch.utils.data.default_collate([items[2]]))
    for key in ("image", "depth", "valid", "intrinsics", "pose"):
        assert one[key].shape == items[2][key].shape and torch.equal(one[key], of_batch[key][0])
    assert one["name"] == "x"
    off = TaskAugmentation(flip_p=0.0, brightness=0, contrast=0, saturation=0, depth_noise=0)
    assert off(b) is b


def test_task_augmentation_through_fine_grained_tasks():
    ds = create_dataset("synthetic/hm3d", "train", size=(12, 16), environments=4, views_per_environment=2)
    loader = torch.utils.data.DataLoader(ds, batch_size=4)
    source = next(iter(loader))
    tasks = FineGrainedTasks([source], inner_steps=3,
                             augment=TaskAugmentation(generator=torch.Generator().manual_seed(1)))
    served = list(tasks)
    assert len(served) == 3 and not torch.equal(served[0]["image"], served[1]["image"])  # anew per step
    for batch in served:
        for i in range(4):
            o, it = sample(batch, i), sample(source, i)
            was_flipped = not torch.equal(o["pose"], it["pose"])  # a centred camera keeps its cx
            assert o["intrinsics"][0, 2].item() == pytest.approx(
                15 - it["intrinsics"][0, 2].item() if was_flipped else it["intrinsics"][0, 2].item())
            noise_free = dict(o, depth=it["depth"].flip(-1) if was_flipped else it["depth"])
            torch.testing.assert_close(world_points_by_pixel(noise_free),
                                       world_points_by_pixel(it).flip(1) if was_flipped else world_points_by_pixel(it))


def test_batches_with_mismatched_shapes_are_refused():
    b, _ = batch_of()
    with pytest.raises(ValueError, match=r"intrinsics of shape \(6, 3, 3\)"):
        TaskAugmentation()(dict(b, intrinsics=torch.eye(3)))
    with pytest.raises(ValueError, match="depth of shape"):
        RandomHorizontalFlip(p=1.0)(dict(b, depth=b["depth"][:3]))
    with pytest.raises(ValueError, match="image 3 × H × W"):
        Resize(4)({"image": torch.rand(8, 10)})
    with pytest.raises(TypeError, match="an 'image' tensor"):
        ColorJitter()([b["image"]])
    with pytest.raises(ValueError, match="Invalid flip_p|Invalid p"):
        TaskAugmentation(flip_p=1.5)
    with pytest.raises(ValueError, match="Invalid brightness"):
        TaskAugmentation(brightness=-0.1)
    with pytest.raises(ValueError, match="Invalid std"):
        DepthNoise(float("nan"))
    for bad in ((0, 4), (4,), (4.0, 4), True):
        with pytest.raises((TypeError, ValueError), match="Invalid size"):
            Resize(bad)


# --- resizing: depth, mask, image and intrinsics sample the same pixel centres --------------


@given(h=st.integers(1, 12), w=st.integers(1, 12), new_h=st.integers(1, 12), new_w=st.integers(1, 12),
       seed=st.integers(0, 2**32 - 1))
def test_resized_depth_is_taken_under_each_output_pixel_centre(h, w, new_h, new_w, seed):
    u = torch.arange(w, dtype=torch.float32).expand(1, h, w)
    v = torch.arange(h, dtype=torch.float32)[:, None].expand(1, h, w)
    image = torch.rand(3, h, w, generator=torch.Generator().manual_seed(seed))
    it = {"image": image, "depth": 1 + u + 100 * v, "valid": (u % 2 == 0) & (v % 3 != 1),
          "intrinsics": torch.tensor([[5.0, 0, 2.0], [0, 5.0, 1.0], [0, 0, 1]])}
    out = Resize((new_h, new_w))(it)
    # output pixel (i, j) sits at input coordinates ((j + 0.5)·w/new_w − 0.5, (i + 0.5)·h/new_h − 0.5)
    centre_u = (torch.arange(new_w) + 0.5) * w / new_w - 0.5
    centre_v = (torch.arange(new_h) + 0.5) * h / new_h - 0.5
    src_u = (out["depth"][0] - 1) % 100
    src_v = ((out["depth"][0] - 1) // 100)
    assert (src_u - centre_u[None, :]).abs().max() <= 0.5 + 1e-5  # the input pixel under the centre
    assert (src_v - centre_v[:, None]).abs().max() <= 0.5 + 1e-5
    # the mask comes from the same input pixel as the depth
    assert torch.equal(out["valid"][0], (src_u % 2 == 0) & (src_v % 3 != 1))


def test_resized_image_ramp_agrees_with_the_intrinsics():
    w = 12
    ramp = (torch.arange(w, dtype=torch.float32) / (w - 1)).expand(3, 4, w)
    it = {"image": ramp, "depth": torch.ones(1, 4, w), "intrinsics": torch.eye(3)}
    out = Resize((4, 30))(it)  # upsampling: bilinear is exact on a ramp away from the borders
    k = out["intrinsics"]
    # a point at input column u is at output column k[0, 0]·u + k[0, 2]; invert for each output column
    u_in = (torch.arange(30) - k[0, 2]) / k[0, 0]
    inside = (u_in >= 0) & (u_in <= w - 1)
    torch.testing.assert_close(out["image"][0, 0][inside], (u_in / (w - 1))[inside])


@pytest.mark.parametrize("size", [(4, 4), (8, 25), (3, 7), (16, 10)])
def test_resized_depth_back_projects_onto_the_scene(size):
    """A tilted plane, rendered at 8 × 10, resized: every output pixel back-projects (with the
    new intrinsics) onto the plane within what half an input pixel of depth change allows."""
    h, w = 8, 10
    k = torch.tensor([[9.0, 0, 4.3], [0, 8.0, 3.6], [0, 0, 1]], dtype=torch.float64)
    normal = torch.tensor([0.1, 0.06, 0.4], dtype=torch.float64)  # the plane normal · X = 1

    def render(height, width, intrinsics):
        v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                              torch.arange(width, dtype=torch.float64), indexing="ij")
        rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(intrinsics).T
        return 1 / (rays @ normal), rays

    depth, _ = render(h, w, k)
    out = Resize(size)({"image": torch.rand(3, h, w), "depth": depth[None], "intrinsics": k})
    truth, rays = render(*size, out["intrinsics"])
    points = rays * out["depth"][0, ..., None]
    err = (out["depth"][0] - truth).abs()
    step = max((depth[:, 1:] - depth[:, :-1]).abs().max(), (depth[1:] - depth[:-1]).abs().max()) \
        if h > 1 and w > 1 else 0
    assert err.max() <= step + 1e-9  # within half an input pixel in u and v
    assert ((points @ normal - 1).abs() / normal.norm()).max() <= step * rays.norm(dim=-1).max()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_transforms_on_a_cuda_batch_with_a_cpu_generator():
    b, _ = batch_of()
    cuda = {k: v.cuda() if torch.is_tensor(v) else v for k, v in b.items()}
    pipeline = lambda: Compose([RandomCrop((6, 8), generator=torch.Generator().manual_seed(0)),  # noqa: E731
                                Resize((5, 7)), TaskAugmentation(generator=torch.Generator().manual_seed(1))])
    on_gpu, on_cpu = pipeline()(cuda), pipeline()(b)
    for key in ("image", "depth", "valid", "intrinsics", "pose"):
        assert on_gpu[key].device.type == "cuda"
        torch.testing.assert_close(on_gpu[key].cpu(), on_cpu[key], rtol=1e-5, atol=1e-5)
