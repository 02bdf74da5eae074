"""The NeRF: rays against the pinhole model, volume rendering, the depth targets, resume, a tiny run."""

import json
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from depth_recipes.cli import main
from depth_recipes.geometry import depth_to_distance
from depth_recipes.nerf import (
    DepthSource,
    HashEncoding,
    NerfSettings,
    RadianceField,
    box_bounds,
    camera_rays,
    depth_targets,
    importance_samples,
    load_results,
    load_views,
    paired_difference,
    parse_depth_sources,
    render_rays,
    render_weights,
    run_nerf,
    scene_rays,
    stratified_samples,
    train_field,
)
from depth_recipes.nerf import supervision as supervision_module

pytestmark = pytest.mark.xdist_group("nerf")  # its module fixture is built once: one worker runs it

TINY = dict(size=(12, 12), train_views=3, test_views=1, rays_per_step=64, samples=12, levels=4, log2_table_size=10,
            max_resolution=64, hidden=16)


def _rotation(a: float, b: float, c: float) -> torch.Tensor:
    f64 = dict(dtype=torch.float64)
    rx = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]], **f64)
    ry = torch.tensor([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]], **f64)
    rz = torch.tensor([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]], **f64)
    return rz @ ry @ rx


@given(st.floats(20, 200), st.floats(20, 200), st.floats(-3, 12), st.floats(-3, 12),
       st.tuples(*[st.floats(-3.1, 3.1)] * 3), st.tuples(*[st.floats(-5, 5)] * 3), st.floats(0.2, 9.0))
def test_rays_project_back_to_their_pixels(fx, fy, cx, cy, angles, centre, t):
    """A point t along pixel (u, v)'s ray projects to (u, v) under K [R | −R c]⁻¹ and lies t from the centre."""
    k = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3], pose[:3, 3] = _rotation(*angles), torch.tensor(centre, dtype=torch.float64)
    h, w = 5, 7
    origins, directions = camera_rays(k, pose, h, w)
    assert origins.shape == directions.shape == (h * w, 3)
    torch.testing.assert_close(directions.norm(dim=-1), torch.ones(h * w, dtype=torch.float64))
    points = origins + t * directions
    camera = (points - pose[:3, 3]) @ pose[:3, :3]  # world to camera: Rᵀ (p − c)
    assert bool((camera[:, 2] > 0).all())  # in front of the camera
    pixels = camera @ k.T
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(pixels[:, 0] / pixels[:, 2], u.reshape(-1), atol=1e-9, rtol=0)
    torch.testing.assert_close(pixels[:, 1] / pixels[:, 2], v.reshape(-1), atol=1e-9, rtol=0)
    torch.testing.assert_close((points - origins).norm(dim=-1), torch.full((h * w,), t, dtype=torch.float64))


def test_the_principal_point_looks_down_the_optical_axis():
    k = torch.tensor([[50.0, 0, 3.0], [0, 50.0, 2.0], [0, 0, 1]])
    pose = torch.eye(4)
    pose[:3, :3] = _rotation(0.3, -0.2, 0.5).float()
    _, directions = camera_rays(k, pose, 5, 7)
    torch.testing.assert_close(directions[2 * 7 + 3], pose[:3, 2])


def test_box_bounds_inside_and_outside():
    low, high = torch.zeros(3), torch.tensor([4.0, 2.0, 4.0])
    origins = torch.tensor([[1.0, 1.0, 1.0], [-1.0, 1.0, 1.0], [-1.0, 5.0, 1.0]])
    directions = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    near, far = box_bounds(origins, directions, low, high, min_near=0.05)
    torch.testing.assert_close(near[:2], torch.tensor([0.05, 1.0]))
    torch.testing.assert_close(far[:2], torch.tensor([3.0, 5.0]))
    assert float(near[2]) == float(far[2])  # it misses the box: an empty interval


@given(st.lists(st.floats(0, 50), min_size=1, max_size=12), st.integers(0, 2**16))
def test_weights_are_nonnegative_and_sum_to_at_most_one(sigmas, seed):
    g = torch.Generator().manual_seed(seed)
    sigma = torch.tensor([sigmas], dtype=torch.float64)
    t = torch.sort(torch.rand(1, len(sigmas), generator=g, dtype=torch.float64) * 5 + 0.1).values
    weights = render_weights(sigma, t, torch.tensor([6.0], dtype=torch.float64))
    assert bool((weights >= 0).all())
    assert float(weights.sum()) <= 1 + 1e-12


class Plane(torch.nn.Module):
    """An opaque wall z = z0 (world), grey, everything in front of it empty."""

    def __init__(self, z0: float) -> None:
        super().__init__()
        self.z0 = z0

    def forward(self, points, directions):
        sigma = torch.where(points[:, 2] >= self.z0, 1e4, 0.0).to(points.dtype)
        return sigma, torch.full_like(points, 0.5)


def test_an_opaque_plane_renders_its_distance_and_colour():
    k = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    origins, directions = camera_rays(k, torch.eye(4), 16, 16)
    z0 = 2.0
    near, far = torch.full((256,), 0.05), torch.full((256,), 6.0)
    out = render_rays(Plane(z0), origins, directions, near, far, samples=512, jitter=False)
    expected = z0 / directions[:, 2]  # along the ray, not the planar z0
    torch.testing.assert_close(out["opacity"], torch.ones(256))
    assert float((out["distance"] - expected).abs().max()) < 6.0 / 512 + 1e-4
    torch.testing.assert_close(out["color"], torch.full((256, 3), 0.5))
    assert float((out["distance"] - z0).abs().max()) > 0.2  # the corners' planar depth is far off


def test_the_depth_target_of_a_planar_depth_map_is_what_the_nerf_renders():
    """A camera facing a wall at planar depth z0: the gt target d* equals the distance an opaque
    field renders along every ray, and the planar depth does not (off the optical axis)."""
    k = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    view = {"image": torch.zeros(3, 16, 16), "depth": torch.full((1, 16, 16), 2.0), "intrinsics": k,
            "pose": torch.eye(4), "valid": torch.ones(1, 16, 16, dtype=torch.bool)}
    origins, directions = camera_rays(k, torch.eye(4), 16, 16)
    near, far = torch.full((1, 256), 0.05), torch.full((1, 256), 6.0)
    target, mask = depth_targets(DepthSource("gt"), [view], near, far, torch.device("cpu"))
    rendered = render_rays(Plane(2.0), origins, directions, near[0], far[0], samples=512, jitter=False)["distance"]
    assert bool(mask.all())
    assert float((rendered - target[0]).abs().mean()) < 0.01  # the L1 depth loss of the true scene: ~0
    assert float((rendered - 2.0).abs().mean()) > 0.1  # against planar depth it would not be


def test_an_empty_ray_renders_the_background_at_the_far_bound():
    empty = lambda points, directions: (torch.zeros(len(points)), torch.zeros_like(points))  # noqa: E731
    out = render_rays(empty, torch.zeros(2, 3), torch.tensor([[0, 0, 1.0], [1.0, 0, 0]]), torch.full((2,), 0.1),
                      torch.tensor([3.0, 4.0]), samples=8, background=1.0)
    torch.testing.assert_close(out["opacity"], torch.zeros(2))
    torch.testing.assert_close(out["distance"], torch.tensor([3.0, 4.0]))
    torch.testing.assert_close(out["color"], torch.ones(2, 3))


def test_importance_samples_follow_the_weights():
    near, far = torch.full((1,), 1.0), torch.full((1,), 5.0)
    t = stratified_samples(near, far, 16, jitter=False)
    weights = torch.zeros(1, 16)
    weights[0, 8] = 1.0  # all the mass in [t_8, t_9)
    extra = importance_samples(t, weights, far, 64, generator=torch.Generator().manual_seed(0))
    inside = (extra >= t[0, 8]) & (extra <= t[0, 9])
    assert float(inside.float().mean()) > 0.9
    assert bool(((extra >= 1.0) & (extra <= 5.0)).all())
    g = torch.Generator().manual_seed(1)
    jittered = stratified_samples(near.expand(50), far.expand(50), 4, generator=g)
    bins = 1.0 + torch.arange(5) * 1.0
    assert bool(((jittered >= bins[:-1]) & (jittered <= bins[1:])).all())  # one draw in each bin


def test_hash_encoding_dense_levels_interpolate_their_vertices():
    enc = HashEncoding(levels=3, features_per_level=2, log2_table_size=12, base_resolution=4, max_resolution=32)
    assert enc.dense_levels == 2  # 5³ and 11³ corners fit in 4096 entries, 33³ do not
    with torch.no_grad():
        enc.table.copy_(torch.randn_like(enc.table))
    vertex = torch.tensor([[1, 2, 3]])  # a vertex of the coarsest grid (resolution 4)
    features = enc(vertex / 4.0)
    index = 1 + 2 * 5 + 3 * 25  # one to one: x + y (N + 1) + z (N + 1)²
    torch.testing.assert_close(features[0, :2], enc.table[index])
    # Continuity across a cell face, and a gradient to the eight corners only.
    a, b = enc(torch.tensor([[0.3749999, 0.6, 0.2]])), enc(torch.tensor([[0.3750001, 0.6, 0.2]]))
    torch.testing.assert_close(a, b, atol=1e-4, rtol=0)
    enc(torch.rand(1, 3)).sum().backward()
    assert int((enc.table.grad.abs().sum(-1) > 0).sum()) <= 3 * 8
    with pytest.raises(ValueError, match="Invalid max_resolution"):
        HashEncoding(base_resolution=16, max_resolution=8)


@pytest.fixture(scope="module")
def tiny_scene():
    return load_views("replica:14", 3, 1, (12, 12))


def test_gt_targets_are_ray_distances_and_run_predictions_are_masked(tiny_scene, monkeypatch):
    rays = scene_rays(tiny_scene.train, tiny_scene.low, tiny_scene.high)
    near, far = rays.near.reshape(3, -1), rays.far.reshape(3, -1)
    distance, mask = depth_targets(DepthSource("gt"), tiny_scene.train, near, far, torch.device("cpu"))
    view = tiny_scene.train[0]
    k = view["intrinsics"]
    planar = view["depth"][0]
    expected = depth_to_distance(planar, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
    torch.testing.assert_close(distance[0], expected.reshape(-1))
    assert bool(mask.all())
    assert float((distance[0] - planar.reshape(-1)).abs().max()) > 0.1  # not the planar depth
    assert depth_targets(DepthSource("none"), tiny_scene.train, near, far, torch.device("cpu")) is None

    # A depth model's prediction: saturated at its range ends, or beyond the room: masked.
    fake = torch.stack([v["depth"][0] for v in tiny_scene.train]).clone()
    fake[0, 0, 0], fake[0, 0, 1], fake[0, 0, 2], fake[0, 0, 3] = 0.1, 10.0, float("nan"), 30.0
    monkeypatch.setattr(supervision_module, "predict_depth", lambda run, images, device: (fake.clone(), 0.1, 10.0))
    distance, mask = depth_targets(DepthSource("dsl", tiny_scene.low), tiny_scene.train, near, far,
                                   torch.device("cpu"))
    assert mask[0, :4].tolist() == [False, False, False, False] and bool(mask[0, 4:].all())
    assert bool(torch.isfinite(distance).all())


def test_a_run_folder_depth_model_supervises(tmp_path, tiny_scene):
    from safetensors.torch import save_file

    from depth_recipes.recipes import create_recipe
    from depth_recipes.training import build_model

    recipe = create_recipe("supervised", overrides={"model.encoder": "resnet18", "data.size": [16, 16]})
    run = tmp_path / "dsl"
    run.mkdir()
    (run / "config.yaml").write_text(recipe.to_yaml())
    torch.manual_seed(0)
    save_file(build_model(recipe.config).state_dict(), str(run / "model.safetensors"))
    (source,) = parse_depth_sources([str(run)])
    assert source.key == "dsl"
    rays = scene_rays(tiny_scene.train, tiny_scene.low, tiny_scene.high)
    distance, mask = depth_targets(source, tiny_scene.train, rays.near.reshape(3, -1), rays.far.reshape(3, -1),
                                   torch.device("cpu"))
    assert distance.shape == mask.shape == (3, 144)
    assert bool((distance[mask] >= rays.near.reshape(3, -1)[mask]).all())


def test_bad_depth_sources_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        parse_depth_sources([str(tmp_path / "missing")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no config.yaml"):
        parse_depth_sources([str(tmp_path / "empty")])
    with pytest.raises(ValueError, match="given twice"):
        parse_depth_sources(["gt", "gt"])
    for bad in (dict(steps=0), dict(size=(4, 4)), dict(depth_weight=-1.0), dict(scene="replica:99"),
                dict(scene="nowhere")):
        with pytest.raises(ValueError, match="Invalid"):
            NerfSettings(**bad)
    assert NerfSettings(scene="synthetic/replica").scene == "replica:14"  # the first test environment


def test_resume_is_bit_identical(tmp_path, tiny_scene):
    settings = NerfSettings(**TINY, steps=6, checkpoint_every=2, importance=4)
    rays = scene_rays(tiny_scene.train, tiny_scene.low, tiny_scene.high)
    targets = depth_targets(DepthSource("gt"), tiny_scene.train, rays.near.reshape(3, -1), rays.far.reshape(3, -1),
                            torch.device("cpu"))
    flat = (targets[0].reshape(-1), targets[1].reshape(-1))
    whole, _ = train_field(settings, tiny_scene, rays, flat, tmp_path / "whole", torch.device("cpu"), progress=False)
    train_field(settings, tiny_scene, rays, flat, tmp_path / "split", torch.device("cpu"), progress=False,
                stop_after=3)  # killed after step 3: the checkpoint holds step 3
    assert torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)["step"] == 3
    resumed, stats = train_field(settings, tiny_scene, rays, flat, tmp_path / "split", torch.device("cpu"),
                                 progress=False)
    assert stats["steps"] == 6
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="other settings"):
        train_field(NerfSettings(**TINY, steps=7), tiny_scene, rays, flat, tmp_path / "split", torch.device("cpu"))


@pytest.mark.slow
def test_gt_depth_beats_none_on_held_out_depth(tmp_path):
    settings = NerfSettings(scene="replica:14", size=(20, 20), train_views=6, test_views=2, steps=150,
                            rays_per_step=128, samples=24, levels=6, log2_table_size=12, max_resolution=128,
                            hidden=32, depth_weight=0.1)
    results = run_nerf(tmp_path / "nerf", settings, ["none", "gt"], progress=False, log=lambda *_: None)
    assert set(results) == {"none", "gt"}
    assert results["gt"]["depth_mae"] < 0.7 * results["none"]["depth_mae"]
    assert results["gt"]["supervised_fraction"] == 1.0 and results["none"]["supervised_fraction"] == 0.0
    saved = json.loads((tmp_path / "nerf" / "results.json").read_text())
    assert saved == results
    # The same command again trains nothing; another protocol in the folder is refused.
    again = run_nerf(tmp_path / "nerf", settings, ["gt"], progress=False, log=lambda *_: None)
    assert again["gt"] == results["gt"]
    with pytest.raises(ValueError, match="steps=150"):
        run_nerf(tmp_path / "nerf", NerfSettings(**{**settings.__dict__, "steps": 151}), ["gt"], progress=False)


def test_the_command_writes_results_and_report(tmp_path, capsys):
    out = tmp_path / "nerf"
    status = main(["nerf", "--out", str(out), "--scene", "replica:15", "--train-views", "2", "--test-views", "1",
                   "--size", "10", "12", "--steps", "3", "--depth", "none", "gt", "--depth-weight", "0.5",
                   "--seed", "1", "--device", "cpu"])
    assert status == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"none", "gt"}
    for metrics in results.values():
        assert {"psnr", "ssim", "depth_mae"} <= set(metrics) and all(math.isfinite(metrics[k]) for k in ("psnr",
                                                                                                       "ssim"))
    page = (out / "report.html").read_text()
    assert "<table>" in page and page.count("data:image/png;base64") >= 2
    assert json.loads((out / "config.json").read_text())["size"] == [10, 12]
    capsys.readouterr()


@pytest.mark.parametrize("argv, message", [
    (["--depth", "missing_run"], "no such run folder"),
    (["--scene", "kitchen"], "Invalid scene"),
    (["--steps", "-1"], "Invalid steps"),
    (["--size", "4", "64"], "Invalid size"),
    (["--device", "tpu"], "Invalid --device"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    assert main(["nerf", "--out", str(tmp_path / "n"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_the_field_maps_the_box_to_the_grid():
    field = RadianceField(torch.tensor([-1.0, 0, 0]), torch.tensor([1.0, 2, 2]), levels=2, log2_table_size=8,
                          max_resolution=32, hidden=8)
    sigma, rgb = field(torch.tensor([[0.0, 1, 1], [5.0, 5, 5]]), torch.tensor([[0, 0, 1.0], [1.0, 0, 0]]))
    assert sigma.shape == (2,) and rgb.shape == (2, 3) and bool((sigma > 0).all())
    assert bool(((rgb >= 0) & (rgb <= 1)).all())
    with pytest.raises(ValueError, match="Invalid scene box"):
        RadianceField(torch.zeros(3), torch.zeros(3))


def test_paired_differences_over_folders(tmp_path):
    for name, (a, b) in {"s0": (20.0, 21.0), "s1": (22.0, 23.0), "s2": (25.0, 26.0)}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps({"dsl": {"psnr": a, "depth_mae": 1.0},
                                                                   "meta": {"psnr": b, "depth_mae": 1.5}}))
    results = load_results([tmp_path / n for n in ("s0", "s1", "s2")])
    same = paired_difference(results, "dsl", "meta", "psnr")
    assert same["mean"] == pytest.approx(1.0) and same["low"] == pytest.approx(1.0) == same["high"]
    assert same["wins"] == 3 and same["n"] == 3
    worse = paired_difference(results, "dsl", "meta", "depth_mae")
    assert worse["mean"] == pytest.approx(0.5) and worse["wins"] == 0  # a higher error is no win
    with pytest.raises(ValueError, match="No folder holds both"):
        paired_difference(results, "dsl", "gt", "psnr")
    with pytest.raises(FileNotFoundError, match="No NeRF results"):
        load_results([tmp_path / "nowhere"])
