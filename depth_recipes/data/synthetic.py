"""A procedural indoor RGB-D generator: box rooms with furniture, deterministic per seed.

A scene (an *environment*) is a box room (floor, four walls, ceiling) with cuboid furniture,
each surface with a base colour and a depth-irrelevant texture (stripes, checks, wood grain,
noise, paintings on walls), lit by a point light and ambient light. A *view* is a pinhole
camera inside it. Rays are cast in closed form (slab tests against the furniture, the room's
far faces from inside), so an image and its exact planar depth come out together. Object
boundaries make depth-relevant edges; textures make edges that carry no depth.

Presets stand in for the paper's datasets by the properties it names:

* ``replica``: few environments (18), little variety, many views each;
* ``hm3d``: hundreds of environments;
* ``hypersim``: many environments, from small rooms to large open spaces;
* ``va``: arbitrary camera pitch and roll, hard lighting (test only);
* ``nyu``: small rooms, near-frontal cameras, sensor noise and holes (test only).

``environments=`` sets the scene variety (the paper's Table 1 question); train and test never
share an environment.
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import Tensor

from ..files import atomic_write
from ..seeds import generator_of
from .datasets import DepthDataset, field_of_view_intrinsics
from .transforms import check_size

__all__ = ["Preset", "PRESETS", "VAL_SEED_OFFSET", "SyntheticDataset", "render_view", "make_scene"]


@dataclass(frozen=True)
class Preset:
    """The distribution of one synthetic dataset's rooms and cameras: environments and views per
    environment, room sizes (metres), furniture count, camera pitch, roll and field of view (degrees),
    lighting, and for test sets sensor noise and depth holes.
    """
    environments: int
    views_per_environment: int
    room_width: tuple[float, float]  # metres, x and z extents drawn independently
    room_height: tuple[float, float]
    furniture: tuple[int, int]
    pitch_deg: float  # camera pitch drawn in ±pitch_deg
    roll_deg: float
    fov_deg: tuple[float, float]
    ambient: tuple[float, float]
    light_strength: tuple[float, float]
    sensor_noise: float = 0.0  # relative depth noise std
    holes: bool = False
    test_only: bool = False
    test_fraction: float = 0.2


PRESETS: dict[str, Preset] = {
    "replica": Preset(18, 200, (3.0, 6.0), (2.4, 2.8), (3, 6), 10, 0, (60, 70), (0.35, 0.45), (0.8, 1.0)),
    "hm3d": Preset(800, 40, (2.5, 8.0), (2.3, 3.2), (1, 8), 12, 0, (60, 75), (0.25, 0.5), (0.6, 1.2)),
    "hypersim": Preset(460, 40, (2.5, 16.0), (2.4, 5.0), (2, 10), 15, 3, (55, 75), (0.2, 0.5), (0.6, 1.5)),
    "va": Preset(30, 120, (3.0, 8.0), (2.4, 3.5), (2, 8), 45, 30, (60, 80), (0.05, 0.15), (1.5, 2.5),
                 test_only=True),
    "nyu": Preset(60, 40, (2.5, 4.5), (2.4, 2.8), (2, 6), 5, 2, (55, 60), (0.3, 0.45), (0.7, 1.0),
                  sensor_noise=0.01, holes=True, test_only=True),
}
"""The synthetic stand-ins of the paper's datasets, by name (`synthetic/<name>`); `va` and `nyu` are test-only."""

VAL_SEED_OFFSET = 1_000_003  # the "val" split: the test environments' indices, other rooms
"""Added to the environment seeds of the `val` split: the test environments' indices, other rooms."""
PATTERNS = 5  # plain, stripes, checks, wood grain, noise


def _uniform(g: torch.Generator, low: float, high: float, *shape: int) -> Tensor:
    return low + (high - low) * torch.rand(shape or (), generator=g)


@dataclass(frozen=True)
class Scene:
    size: Tensor  # room extents (x, y, z); the room spans [0, size]
    box_lo: Tensor  # furniture boxes, [B, 3]
    box_hi: Tensor
    colors: Tensor  # per surface (6 room faces, then boxes): two colours, [S, 2, 3]
    pattern: Tensor  # [S] pattern id
    period: Tensor  # [S] texture period in metres
    paintings: Tensor  # [P, 6]: wall face, centre a, centre b, half width, half height, grey
    light: Tensor  # position, [3]
    ambient: float
    light_strength: float


@functools.lru_cache(maxsize=4096)  # layouts are deterministic per environment: draw each once
def make_scene(preset: Preset, environment: int, seed: int = 0, name: str = "") -> Scene:
    """The room of environment `environment` of `preset` (its size, furniture boxes, surface colours
    and patterns, paintings, a light), drawn deterministically from (`name`, `seed`, `environment`)
    and cached.
    """
    g = generator_of("scene", name, seed, environment)
    size = torch.stack([_uniform(g, *preset.room_width), _uniform(g, *preset.room_height),
                        _uniform(g, *preset.room_width)])
    n_boxes = int(torch.randint(preset.furniture[0], preset.furniture[1] + 1, (), generator=g))
    extent = torch.stack([_uniform(g, 0.3, 1.8, n_boxes), _uniform(g, 0.3, 1.6, n_boxes),
                          _uniform(g, 0.3, 1.2, n_boxes)], dim=1)
    extent = torch.minimum(extent, size * 0.45)
    corner = torch.rand(n_boxes, 3, generator=g) * (size - extent)
    corner[:, 1] = 0.0  # furniture stands on the floor
    if n_boxes:
        corner[::3, 1] = (size[1] - extent[::3, 1]) * torch.rand(len(corner[::3]), generator=g) * 0.5
    surfaces = 6 + n_boxes
    base = torch.rand(surfaces, 3, generator=g) * 0.7 + 0.15
    second = (base * _uniform(g, 0.5, 0.9, surfaces, 1)).clamp(0, 1)
    n_paintings = int(torch.randint(0, 5, (), generator=g))
    paintings = torch.stack([
        torch.randint(0, 4, (n_paintings,), generator=g).float(),  # wall index 0..3
        torch.rand(n_paintings, generator=g), _uniform(g, 0.45, 0.7, n_paintings),  # centre (fractions)
        _uniform(g, 0.2, 0.6, n_paintings), _uniform(g, 0.15, 0.4, n_paintings),  # half extents (m)
        torch.rand(n_paintings, generator=g),
    ], dim=1) if n_paintings else torch.zeros(0, 6)
    light = size * torch.tensor([0.5, 0.92, 0.5]) + (torch.rand(3, generator=g) - 0.5) * size * torch.tensor(
        [0.6, 0.0, 0.6])
    return Scene(size, corner, corner + extent, torch.stack([base, second], 1),
                 torch.randint(0, PATTERNS, (surfaces,), generator=g), _uniform(g, 0.1, 0.6, surfaces),
                 paintings, light, float(_uniform(g, *preset.ambient)), float(_uniform(g, *preset.light_strength)))


def _min3(values: Tensor) -> tuple[Tensor, Tensor]:
    """Minimum over the leading axis of a [3, N] tensor, and its index, by elementwise ops."""
    v0, v1, v2 = values
    m01 = torch.minimum(v0, v1)
    index = torch.where(v2 < m01, 2, torch.where(v1 < v0, 1, 0))
    return torch.minimum(m01, v2), index


def _max3(values: Tensor) -> tuple[Tensor, Tensor]:
    """Maximum over the leading axis of a [3, ...] tensor, and its index, by elementwise ops."""
    value, index = _min3(-values)
    return -value, index


def _screen_rectangles(lo: Tensor, hi: Tensor, eye: Tensor, rot: Tensor, fx: float, fy: float, cx: float,
                       cy: float, h: int, w: int) -> list[tuple[int, tuple[int, int, int, int]]]:
    """(box, (v0, v1, u0, u1)) for each box that may be seen: the pixels its projection covers.

    Boxes wholly outside one plane of the view frustum are culled; a box reaching behind the
    camera gets the whole image, since its projection is unbounded.
    """
    if not len(lo):
        return []
    pick = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=torch.bool)
    corners = torch.where(pick, hi[:, None], lo[:, None])  # [B, 8, 3]
    x, y, z = ((corners - eye) @ rot).unbind(-1)  # camera frame
    planes = torch.stack([fx * x + (cx + 0.5) * z, (w - 0.5 - cx) * z - fx * x,  # u in [-0.5, w - 0.5]
                          fy * y + (cy + 0.5) * z, (h - 0.5 - cy) * z - fy * y, z - 1e-4])  # [5, B, 8]
    seen = ~(planes < 0).all(dim=2).any(dim=0)
    z_safe = z.clamp(min=1e-6)
    u, v = fx * x / z_safe + cx, fy * y / z_safe + cy
    rectangles = []
    for box in seen.nonzero()[:, 0].tolist():
        if bool((z[box] <= 1e-4).any()):
            rectangles.append((box, (0, h, 0, w)))
            continue
        u0, u1 = max(0, math.floor(float(u[box].min()))), min(w, math.ceil(float(u[box].max())) + 1)
        v0, v1 = max(0, math.floor(float(v[box].min()))), min(h, math.ceil(float(v[box].max())) + 1)
        if u0 < u1 and v0 < v1:
            rectangles.append((box, (v0, v1, u0, u1)))
    return rectangles


def _rotation(yaw: float, pitch: float, roll: float) -> Tensor:
    """Camera-to-world rotation; camera axes x right, y down, z forward; world y up."""
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    flip = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])  # camera y down → world y up
    r_roll = torch.tensor([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
    r_pitch = torch.tensor([[1.0, 0, 0], [0, cp, -sp], [0, sp, cp]])
    r_yaw = torch.tensor([[cy, 0, sy], [0, 1.0, 0], [-sy, 0, cy]])
    return r_yaw @ r_pitch @ r_roll @ flip


def _textures(scene: Scene, surface: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Per-pixel colour [3, N] from each pixel's surface id and in-face coordinates (a, b)."""
    period = scene.period.index_select(0, surface)
    kind = scene.pattern.index_select(0, surface)
    phase_a, phase_b = a / period, b / period
    stripes = (torch.sin(2 * math.pi * phase_a) > 0).float()
    checks = ((phase_a.floor() + phase_b.floor()).long() & 1).float()
    grain = 0.5 + 0.5 * torch.sin(2 * math.pi * (phase_a * 4 + 0.6 * torch.sin(phase_b * 3)))
    noise = torch.frac(torch.sin((a * 12.9898 + b * 78.233) * 7.0) * 43758.5453).abs()
    mix = torch.where(kind == 1, stripes, torch.where(kind == 2, checks, torch.where(kind == 3, grain, noise)))
    mix = torch.where(kind == 0, 0.0, mix)
    first, second = scene.colors.permute(1, 2, 0)  # each [3, S]: channels first, gathers along N
    return torch.lerp(first.index_select(1, surface), second.index_select(1, surface), mix)


def render_view(scene: Scene, preset: Preset, environment: int, view: int, size: tuple[int, int],
                seed: int = 0, name: str = "") -> dict:
    """Image, planar depth, valid mask, intrinsics and pose (camera-to-world, 4 × 4; camera x right,
    y down, z forward; world y up) of one view of ``scene``."""
    g = generator_of("view", name, seed, environment, view)
    h, w = size
    intrinsics = field_of_view_intrinsics(h, w, float(_uniform(g, *preset.fov_deg)))
    fx, fy, cx, cy = (float(intrinsics[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    margin = torch.tensor([0.3, 0.0, 0.3])
    for _ in range(20):  # a camera position outside the furniture (and 0.2 m clear of it)
        eye = margin + torch.rand(3, generator=g) * (scene.size - 2 * margin)
        eye[1] = float(_uniform(g, 1.0, min(1.8, float(scene.size[1]) - 0.3)))
        if not ((eye > scene.box_lo - 0.2) & (eye < scene.box_hi + 0.2)).all(dim=1).any():
            break
    to_centre = scene.size / 2 - eye  # look roughly into the room, not at the nearest wall
    yaw = math.atan2(float(to_centre[0]), float(to_centre[2])) + math.radians(float(_uniform(g, -70, 70)))
    rot = _rotation(yaw,
                    math.radians(float(_uniform(g, -preset.pitch_deg, preset.pitch_deg))),
                    math.radians(float(_uniform(g, -preset.roll_deg, preset.roll_deg))))

    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                          indexing="ij")
    # Axis-first layout ([3, N]): reductions over the three axes become elementwise ops.
    rays_cam = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)]).reshape(3, -1)
    d = rot @ rays_cam  # world directions whose camera z is 1: ray parameter t = planar depth
    d.masked_fill_(d == 0, 1e-12)  # keeps 1/d finite in sign for axis-parallel rays
    inv = 1.0 / d
    eye_c = eye[:, None]

    # The room seen from inside: the nearest far face along each axis.
    t, axis = _min3(torch.where(d > 0, (scene.size[:, None] - eye_c) * inv, -eye_c * inv))
    positive = d.gather(0, axis[None])[0] > 0
    surface = axis * 2 + positive.long()  # faces: x−, x+, y−, y+, z−, z+
    normal_axis, normal_sign = axis, torch.where(positive, -1.0, 1.0)

    # Furniture: a slab test per box, over the pixels of its screen-space bounding rectangle.
    grid = (3, h, w)
    d_img, inv_img = d.view(grid), inv.view(grid)
    t_img, surface_img = t.view(h, w), surface.view(h, w)
    axis_img, sign_img = normal_axis.view(h, w), normal_sign.view(h, w)
    for box, (v0, v1, u0, u1) in _screen_rectangles(scene.box_lo, scene.box_hi, eye, rot, fx, fy, cx, cy, h, w):
        inv_blk = inv_img[:, v0:v1, u0:u1]
        t1 = (scene.box_lo[box] - eye)[:, None, None] * inv_blk
        t2 = (scene.box_hi[box] - eye)[:, None, None] * inv_blk
        t_enter, t_exit = torch.minimum(t1, t2), torch.maximum(t1, t2)
        t_far = torch.minimum(torch.minimum(t_exit[0], t_exit[1]), t_exit[2])
        t_near, entry_axis = _max3(t_enter)  # the axis entered last is the face hit
        t_blk = t_img[v0:v1, u0:u1]
        hit = (t_far >= t_near) & (t_near > 1e-4) & (t_near < t_blk)
        t_img[v0:v1, u0:u1] = torch.where(hit, t_near, t_blk)
        surface_img[v0:v1, u0:u1] = torch.where(hit, 6 + box, surface_img[v0:v1, u0:u1])
        axis_img[v0:v1, u0:u1] = torch.where(hit, entry_axis, axis_img[v0:v1, u0:u1])
        facing = -torch.sign(d_img[:, v0:v1, u0:u1].gather(0, entry_axis[None])[0])
        sign_img[v0:v1, u0:u1] = torch.where(hit, facing, sign_img[v0:v1, u0:u1])

    x, y, z = (eye_c + t * d).unbind(0)  # hit points; in-face coordinates (a, b) follow
    a = torch.where(normal_axis == 0, z, x)
    b = torch.where(normal_axis == 1, z, y)
    albedo = _textures(scene, surface, a, b)

    if len(scene.paintings):  # flat paintings on the walls: texture, not geometry
        face, ca, cb, half_w, half_h, grey = scene.paintings.T[:, :, None]  # each [P, 1]
        wall_index = torch.tensor([0, 1, -1, -1, 2, 3, -1]).index_select(0, surface.clamp(max=6))
        along = torch.where(face < 2, scene.size[2], scene.size[0])
        on = ((wall_index == face.long()) & ((a - ca * along).abs() < half_w)
              & ((b - cb * scene.size[1]).abs() < half_h))  # [P, N]
        colours = torch.cat([grey, 1 - grey, 0.5 * grey + 0.25], dim=1).T  # [3, P]
        topmost = (on.long() * torch.arange(colours.shape[1])[:, None]).amax(0)  # the last painting hung wins
        painted = colours.index_select(1, topmost) * (0.6 + 0.4 * torch.sin(a * 9) ** 2)
        albedo = torch.where(on.any(0), painted, albedo)

    to_light = scene.light[:, None] - torch.stack([x, y, z])
    distance2 = (to_light**2).sum(0)
    facing = to_light.gather(0, normal_axis[None])[0] * normal_sign  # normal · (light − point)
    lambert = (facing / distance2.sqrt()).clamp(min=0)
    shade = scene.ambient + scene.light_strength * lambert * 6.0 / (3.0 + distance2)
    image = (albedo * shade).clamp(0, 1).reshape(3, h, w)
    depth = t.reshape(1, h, w)

    valid = torch.ones_like(depth, dtype=torch.bool)
    if preset.sensor_noise:
        depth = depth * (1 + preset.sensor_noise * torch.randn(depth.shape, generator=g))
    if preset.holes:  # specular and out-of-range dropouts of a structured-light sensor
        for _ in range(int(torch.randint(1, 4, (), generator=g))):
            y0, x0 = int(torch.randint(0, h, (), generator=g)), int(torch.randint(0, w, (), generator=g))
            valid[:, y0 : y0 + h // 10 + 1, x0 : x0 + w // 8 + 1] = False
        valid &= depth <= 8.0
    pose = torch.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, eye
    return {"image": image, "depth": depth, "valid": valid, "intrinsics": intrinsics, "pose": pose,
            "name": f"{name}/env{environment:04d}/view{view:04d}"}


class SyntheticDataset(DepthDataset):
    """``create_dataset("synthetic/<preset>", split)``: a procedural RGB-D dataset, no download.

    Args:
        preset: one of `PRESETS`.
        split: ``"train"``, ``"test"`` or ``"val"``. Train and test environments never overlap;
            ``"val"`` renders the test partition's environments with another scene seed
            (`VAL_SEED_OFFSET` added), so its rooms are new draws from the same preset,
            disjoint from both: pilot runs and hyperparameter choices look at it, never at test.
        environments: total environments (train + test): the scene-variety knob.
        views_per_environment: views rendered per environment.
        size: (H, W) of the renders, two positive ints (one int: a square).
        seed: changes every scene and camera.
        cache_dir: a folder to keep renders in (written atomically through a temporary file
            unique to the process and thread, read back with ``torch.load(weights_only=True)``).
            A cache file that cannot be read, is empty, or holds anything but this view at this
            size (a foreign or stale file) is rendered again and overwritten, with a
            ``RuntimeWarning`` naming it.
        supersample: render the image at ``supersample`` × the size and area-downsample it, as
            a camera integrates light over a pixel: at small sizes the textures (stripes, wood
            grain) are finer than a pixel and alias into moiré otherwise. Scenes, cameras, depth
            (rendered at the pixel centres) and masks are those of ``supersample=1``.
    """

    def __init__(self, preset: str = "replica", split: str = "train", *, environments: int | None = None,
                 views_per_environment: int | None = None, size: tuple[int, int] = (128, 128), seed: int = 0,
                 cache_dir: str | os.PathLike | None = None, transform=None, cap: float | None = None,
                 supersample: int = 1) -> None:
        super().__init__(transform, cap)
        if preset not in PRESETS:
            raise ValueError(f"Unknown synthetic preset {preset!r}; valid: {sorted(PRESETS)}")
        if split not in ("train", "test", "val"):
            raise ValueError(f"Invalid split: {split!r} (expected 'train', 'test' or 'val')")
        config = PRESETS[preset]
        size = check_size("size", size)
        for name, value in (("environments", environments), ("views_per_environment", views_per_environment),
                            ("seed", seed)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise TypeError(f"Invalid {name}: {value!r} (expected an int)")
        if environments is not None:
            if environments < (1 if config.test_only else 2):
                raise ValueError(f"Invalid environments: {environments} (train and test need one each)")
            config = replace(config, environments=environments)
        if views_per_environment is not None:
            if views_per_environment < 1:
                raise ValueError(f"Invalid views_per_environment: {views_per_environment}")
            config = replace(config, views_per_environment=views_per_environment)
        if isinstance(supersample, bool) or not isinstance(supersample, int) or supersample < 1:
            raise ValueError(f"Invalid supersample: {supersample!r} (a positive int)")
        self.supersample = supersample
        if config.test_only and split == "train":
            raise ValueError(f"synthetic/{preset} is a test-only preset (as the dataset it stands for)")
        n_test = config.environments if config.test_only else max(1, round(config.environments * config.test_fraction))
        n_train = config.environments - n_test
        self.environment_ids = list(range(n_train)) if split == "train" else list(range(n_train, config.environments))
        if split == "val":
            seed += VAL_SEED_OFFSET
        self.preset_name, self.preset, self.size, self.seed = preset, config, size, seed
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.samples = [(e, v) for e in self.environment_ids for v in range(config.views_per_environment)]

    def load(self, sample) -> dict:
        environment, view = sample
        cached = None
        if self.cache_dir is not None:
            h, w = self.size
            ss = f"_ss{self.supersample}" if self.supersample > 1 else ""
            cached = self.cache_dir / self.preset_name / f"s{self.seed}_{h}x{w}{ss}_e{environment}_v{view}.pt"
            if cached.is_file():
                item = self._read_cache(cached, f"{self.preset_name}/env{environment:04d}/view{view:04d}")
                if item is not None:
                    return item
        scene = make_scene(self.preset, environment, self.seed, self.preset_name)
        item = render_view(scene, self.preset, environment, view, self.size, self.seed, self.preset_name)
        if self.supersample > 1:
            s, (h, w) = self.supersample, self.size
            fine = render_view(scene, self.preset, environment, view, (h * s, w * s), self.seed, self.preset_name)
            item["image"] = torch.nn.functional.avg_pool2d(fine["image"][None], s)[0]
        if cached is not None:
            _save_atomically(item, cached)
        return item

    def _read_cache(self, path: Path, name: str) -> dict | None:
        """The cached item, or None (with a warning naming the file) when it is not this view's."""
        try:
            item = torch.load(path, weights_only=True)
        except Exception as error:  # truncated, empty, not a torch file, unsafe pickle: render again
            problem = f"cannot be read ({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})"
        else:
            problem = self._cache_problem(item, name)
            if problem is None:
                return item
        warnings.warn(f"Synthetic cache file {path} {problem}; rendering it again", RuntimeWarning, stacklevel=3)
        return None

    def _cache_problem(self, item, name: str) -> str | None:
        h, w = self.size
        shapes = {"image": (3, h, w), "depth": (1, h, w), "valid": (1, h, w), "intrinsics": (3, 3), "pose": (4, 4)}
        if not isinstance(item, dict) or item.get("name") != name:
            return f"does not hold the view {name}"
        for key, shape in shapes.items():
            value = item.get(key)
            if not isinstance(value, Tensor) or tuple(value.shape) != shape:
                return f"holds {key} {getattr(value, 'shape', type(value).__name__)}, expected {shape}"
        if item["valid"].dtype != torch.bool or not item["image"].is_floating_point():
            return "holds tensors of the wrong dtype"
        return None


def _save_atomically(item: dict, path: Path) -> None:
    atomic_write(path, lambda tmp: torch.save(item, tmp))
