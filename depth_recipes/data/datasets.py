"""Loaders for the paper's datasets, in their on-disk formats (the layouts: docs/datasets.md,
"Pointing the loaders at a real download").

Every item is a dict: ``image`` (3 × H × W float in [0, 1]), ``depth`` (1 × H × W metres),
``valid`` (1 × H × W bool), ``intrinsics`` (3 × 3, pixels) and ``name``. The sample list, and
the existence of every file in it, is checked at construction; a malformed file is reported
when it is read. Both errors name the file.
"""

from __future__ import annotations

import abc
import csv
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ..geometry import distance_to_depth
from .io import (
    DatasetFileError,
    DatasetFileNotFoundError,
    read_depth_png,
    read_h5,
    read_npy_depth,
    read_pfm,
    read_rgb,
    require_dir,
    require_file,
)

__all__ = ["DepthDataset", "FolderDataset", "SimSINDataset", "VADataset", "HypersimDataset",
           "NYUv2LabeledDataset", "NYU_INTRINSICS", "intrinsics_matrix"]

NYU_INTRINSICS = (518.857901, 519.469611, 325.582449, 253.736166)  # fx, fy, cx, cy at 640 × 480
"""NYUv2's camera intrinsics (fx, fy, cx, cy) in pixels at 640 × 480."""
HYPERSIM_FOCAL, HYPERSIM_WIDTH = 886.81, 1024


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> Tensor:
    """The 3 × 3 camera matrix of focal lengths `fx`, `fy` and principal point (`cx`, `cy`), in pixels."""
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def distdepth_intrinsics(h: int, w: int) -> Tensor:
    """SimSIN's and VA's normalised intrinsics, fx = fy = cx = cy = 0.5, scaled to the image."""
    return intrinsics_matrix(0.5 * w, 0.5 * h, 0.5 * w, 0.5 * h)


def field_of_view_intrinsics(h: int, w: int, horizontal_fov_deg: float) -> Tensor:
    """A centred pinhole camera with square pixels and the given horizontal field of view."""
    f = (w / 2) / math.tan(math.radians(horizontal_fov_deg) / 2)
    return intrinsics_matrix(f, f, (w - 1) / 2, (h - 1) / 2)


def require_root(root: str | os.PathLike | None, dataset: str) -> Path:
    if root is None:
        raise ValueError(f"{dataset} needs root=<folder of the download>")
    return require_dir(root, f"{dataset} root")


def check_same_size(image: Tensor, depth: Tensor, image_path, depth_path) -> None:
    """RGB and depth must cover the same pixels: a DatasetFileError naming both files otherwise."""
    if image.shape[-2:] != depth.shape[-2:]:
        raise DatasetFileError(f"Image and depth differ in size: {image_path} is "
                               f"{tuple(image.shape[-2:])} (H, W), {depth_path} is {tuple(depth.shape[-2:])}")


class DepthDataset(Dataset, abc.ABC):
    """Base: subclasses fill ``self.samples`` and implement ``load(sample) -> item``."""

    samples: list

    def __init__(self, transform: Callable[[dict], dict] | None = None, cap: float | None = None) -> None:
        self.transform = transform
        self.cap = cap

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        item = self.load(self.samples[index])
        valid = torch.isfinite(item["depth"]) & (item["depth"] > 0)
        if self.cap is not None:
            valid &= item["depth"] <= self.cap
        item["valid"] = valid if "valid" not in item else item["valid"] & valid
        item["depth"] = torch.where(valid, item["depth"], torch.zeros(()))
        return self.transform(item) if self.transform else item

    @abc.abstractmethod
    def load(self, sample) -> dict:
        """Read one sample: a dict with image, depth, intrinsics and name (valid is optional)."""


class FolderDataset(DepthDataset):
    """A plain folder: ``rgb/<stem>.png|jpg`` beside ``depth/<stem>.png|npy|pfm``.

    16-bit PNG depth is multiplied by ``depth_scale`` (0.001 for millimetres); npy and pfm are
    taken as metres times ``depth_scale``. Without ``depth_scale``, 16-bit PNGs whose first map
    has a median above `MILLIMETRE_HINT` (metres) are refused as millimetres (``depth_scale=1``
    takes them as metres). Intrinsics: ``intrinsics=(fx, fy, cx, cy)`` in pixels,
    or an ``intrinsics.txt`` in the root holding those four numbers; by default a 60° horizontal
    field of view. ``split`` picks the subfolder ``root/<split>`` when there is one.
    """

    IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")  # matched case-insensitively (".PNG", ".JPG" too)
    DEPTH_SUFFIXES = (".png", ".npy", ".pfm")

    MILLIMETRE_HINT = 100.0
    """A median 16-bit PNG depth (at scale 1) above this is millimetres, not metres."""

    def __init__(self, root=None, split: str | None = None, *, depth_scale: float | None = None,
                 intrinsics: tuple[float, float, float, float] | None = None, transform=None,
                 cap: float | None = None) -> None:
        super().__init__(transform, cap)
        root = require_root(root, "folder dataset")
        if split is not None and (root / split).is_dir():
            root = root / split
        rgb_dir = require_dir(root / "rgb", "folder dataset image folder")
        depth_dir = require_dir(root / "depth", "folder dataset depth folder")
        depth_by_stem = self._by_stem(depth_dir, self.DEPTH_SUFFIXES)
        self.samples = []
        for stem, image in self._by_stem(rgb_dir, self.IMAGE_SUFFIXES).items():
            if stem not in depth_by_stem:
                raise DatasetFileNotFoundError(f"Missing depth map for {image}: expected {depth_dir / stem}"
                                               f"{{{','.join(self.DEPTH_SUFFIXES)}}}")
            self.samples.append((image, depth_by_stem[stem]))
        if not self.samples:
            raise DatasetFileNotFoundError(f"Folder dataset {rgb_dir} holds no images")
        self.depth_scale = 1.0 if depth_scale is None else depth_scale
        if depth_scale is None:
            self._refuse_millimetres(root)
        if intrinsics is None and (root / "intrinsics.txt").is_file():
            intrinsics = self._read_intrinsics(root / "intrinsics.txt")
        elif intrinsics is not None:
            intrinsics = self._check_intrinsics(intrinsics, "intrinsics=")
        self.intrinsics = intrinsics

    def _refuse_millimetres(self, root: Path) -> None:
        """The first 16-bit PNG depth map read at scale 1: millimetres (its median above
        MILLIMETRE_HINT m) would train and test a model on depths a thousand times too far."""
        depth_path = next((d for _, d in self.samples if d.suffix.lower() == ".png"), None)
        if depth_path is None:
            return
        try:
            depth = read_depth_png(depth_path, 1.0)
        except DatasetFileError:  # named when the item is read
            return
        positive = depth[depth > 0]
        median = float(positive.median()) if positive.numel() else 0.0
        if median > self.MILLIMETRE_HINT:
            raise ValueError(f"Folder dataset {root}: the depth PNGs look like millimetres ({depth_path.name}: median "
                             f"{median:.0f} at depth_scale=1); pass depth_scale=0.001 (data.options: {{folder: "
                             "{depth_scale: 0.001}}), or depth_scale=1 if they are metres")

    @staticmethod
    def _by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
        found: dict[str, Path] = {}
        for path in sorted(folder.iterdir()):
            if path.suffix.lower() not in suffixes:
                continue
            if path.stem in found:
                raise DatasetFileError(f"Two files for one sample: {found[path.stem]} and {path}")
            found[path.stem] = path
        return found

    @staticmethod
    def _check_intrinsics(values, source) -> tuple[float, float, float, float]:
        try:
            fx, fy, cx, cy = (float(v) for v in values)
        except (TypeError, ValueError):
            raise DatasetFileError(f"{source} must hold four numbers fx fy cx cy, got {values!r}") from None
        if not (math.isfinite(cx) and math.isfinite(cy) and 0 < fx < math.inf and 0 < fy < math.inf):
            raise DatasetFileError(f"{source} must hold finite fx fy cx cy with fx, fy > 0, got {values!r}")
        return fx, fy, cx, cy

    @classmethod
    def _read_intrinsics(cls, path: Path) -> tuple[float, float, float, float]:
        try:
            values = path.read_text().split()
        except (OSError, UnicodeDecodeError) as error:
            raise DatasetFileError(f"Could not read {path}: {error}") from error
        return cls._check_intrinsics(values, str(path))

    def load(self, sample) -> dict:
        image_path, depth_path = sample
        image = read_rgb(image_path)
        suffix = depth_path.suffix.lower()
        if suffix == ".png":
            depth = read_depth_png(depth_path, self.depth_scale)
        elif suffix == ".npy":
            depth = read_npy_depth(depth_path) * self.depth_scale
        else:
            depth = read_pfm(depth_path)[:1] * self.depth_scale
        check_same_size(image, depth, image_path, depth_path)
        h, w = image.shape[-2:]
        intrinsics = intrinsics_matrix(*self.intrinsics) if self.intrinsics else field_of_view_intrinsics(h, w, 60.0)
        return {"image": image, "depth": depth, "intrinsics": intrinsics,
                "name": image_path.stem}


class SimSINDataset(DepthDataset):
    """SimSIN renders (Replica, HM3D): ``<folder>/{idx:03d}_{side}.png`` and ``_depth.npy``.

    ``split_file`` lines are ``<folder> <frame_index> <side>`` with side ``l`` (0) or ``r`` (1).
    Intrinsics are normalised fx = fy = cx = cy = 0.5, scaled by the image size. Depth is
    metric planar depth; 0 means no geometry. (DistDepth's 1.312 stereo factor is not applied.)
    """

    def __init__(self, root, split_file, *, transform=None, cap: float | None = 10.0) -> None:
        super().__init__(transform, cap)
        root = require_root(root, "SimSIN")
        split_file = require_file(split_file, "split file")
        self.samples = []
        for number, line in enumerate(split_file.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            parts = line.split()
            if len(parts) != 3 or parts[2] not in ("l", "r") or not parts[1].isdigit():
                raise DatasetFileError(f"{split_file}:{number}: expected '<folder> <frame> l|r', got {line!r}")
            folder, index, side = parts[0], int(parts[1]), "0" if parts[2] == "l" else "1"
            image = require_file(root / folder / f"{index:03d}_{side}.png", "SimSIN image")
            depth = require_file(root / folder / f"{index:03d}_{side}_depth.npy", "SimSIN depth")
            self.samples.append((image, depth, f"{folder}/{index:03d}_{side}"))

    def load(self, sample) -> dict:
        image_path, depth_path, name = sample
        image, depth = read_rgb(image_path), read_npy_depth(depth_path)
        check_same_size(image, depth, image_path, depth_path)
        h, w = image.shape[-2:]
        return {"image": image, "depth": depth, "name": name,
                "intrinsics": distdepth_intrinsics(h, w)}


class VADataset(DepthDataset):
    """VA (test only): ``VA/camera_<c>/<frame:08d>.png`` and
    ``VA/gt_depth_rectify/cam<c>_frame<frame:04d>.depth.pfm``.

    ``list_file`` (``VA_left_all.txt``) holds one image path per line, relative to ``VA/``
    (e.g. ``camera_0/00000000.png``). Intrinsics as SimSIN.
    """

    def __init__(self, root=None, list_file=None, *, transform=None, cap: float | None = 10.0) -> None:
        super().__init__(transform, cap)
        root = require_root(root, "VA")
        va = root / "VA" if (root / "VA").is_dir() else root
        list_file = require_file(list_file or va / "VA_left_all.txt", "VA list file")
        self.samples = []
        for number, line in enumerate(list_file.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            rel = Path(line.split()[0])
            try:
                camera = int(rel.parent.name.split("_")[1])
                frame = int(rel.stem)
            except (IndexError, ValueError):
                raise DatasetFileError(f"{list_file}:{number}: expected camera_<c>/<frame>.png, got {line!r}") from None
            image = require_file(va / rel, "VA image")
            depth = require_file(va / "gt_depth_rectify" / f"cam{camera}_frame{frame:04d}.depth.pfm", "VA depth")
            self.samples.append((image, depth, f"cam{camera}_{frame:08d}"))

    def load(self, sample) -> dict:
        image_path, depth_path, name = sample
        image, depth = read_rgb(image_path), read_pfm(depth_path)[:1]
        check_same_size(image, depth, image_path, depth_path)
        h, w = image.shape[-2:]
        return {"image": image, "depth": depth, "name": name,
                "intrinsics": distdepth_intrinsics(h, w)}


class HypersimDataset(DepthDataset):
    """Hypersim: tone-mapped jpg (or HDR hdf5) and ``depth_meters.hdf5`` distances → planar depth.

    ``split_csv`` is ``metadata_images_split_scene_v1.csv``; rows with
    ``included_in_public_release`` true and ``split_partition_name == split`` are used.
    """

    def __init__(self, root=None, split: str = "train", *, split_csv=None, rgb: str = "tonemap",
                 transform=None, cap: float | None = 20.0) -> None:
        super().__init__(transform, cap)
        if rgb not in ("tonemap", "hdf5"):
            raise ValueError(f"Invalid rgb: {rgb!r} (expected 'tonemap' or 'hdf5')")
        root = require_root(root, "Hypersim")
        split_csv = require_file(split_csv or root / "metadata_images_split_scene_v1.csv", "Hypersim split CSV")
        self.rgb = rgb
        self.samples = []
        needed = ("scene_name", "camera_name", "frame_id", "included_in_public_release", "split_partition_name")
        try:
            with open(split_csv, newline="") as f:
                reader = csv.DictReader(f)
                if reader.fieldnames is None or not set(needed) <= set(reader.fieldnames):
                    raise DatasetFileError(f"{split_csv} lacks the columns {sorted(needed)} "
                                           f"(header: {reader.fieldnames})")
                rows = [(reader.line_num, row) for row in reader]
        except (OSError, UnicodeDecodeError, csv.Error) as error:
            raise DatasetFileError(f"Could not read {split_csv}: {error}") from error
        for line, row in rows:
            values = [row.get(key) for key in needed]
            if any(v is None for v in values) or None in row or not values[2].strip().isdigit() \
                    or values[3].strip().lower() not in ("true", "false"):
                raise DatasetFileError(f"{split_csv}:{line}: expected {', '.join(needed)} with an integer "
                                       f"frame_id and True/False, got {row!r}")
            scene, cam, frame, included, partition = values
            if included.strip().lower() != "true" or partition != split:
                continue
            frame = int(frame)
            images = root / scene / "images"
            rgb_path = (images / f"scene_{cam}_final_preview" / f"frame.{frame:04d}.tonemap.jpg"
                        if rgb == "tonemap" else
                        images / f"scene_{cam}_final_hdf5" / f"frame.{frame:04d}.color.hdf5")
            depth_path = images / f"scene_{cam}_geometry_hdf5" / f"frame.{frame:04d}.depth_meters.hdf5"
            self.samples.append((require_file(rgb_path, "Hypersim image"),
                                 require_file(depth_path, "Hypersim depth"), f"{scene}/{cam}/{frame:04d}"))

    @staticmethod
    def tonemap(hdr: np.ndarray) -> np.ndarray:
        """Hypersim's tone map: scale so the 90th-percentile brightness is 0.8, then gamma 1/2.2."""
        brightness = 0.3 * hdr[..., 0] + 0.59 * hdr[..., 1] + 0.11 * hdr[..., 2]
        p90 = np.percentile(brightness[np.isfinite(brightness)], 90) if np.isfinite(brightness).any() else 0
        scale = 0.8 ** 2.2 / p90 if p90 > 1e-4 else 1.0
        return np.clip(np.power(np.maximum(scale * np.nan_to_num(hdr), 0), 1 / 2.2), 0, 1)

    def load(self, sample) -> dict:
        rgb_path, depth_path, name = sample
        if self.rgb == "tonemap":
            image = read_rgb(rgb_path)
        else:
            hdr = read_h5(rgb_path)
            if hdr.ndim != 3 or hdr.shape[-1] != 3 or not np.issubdtype(hdr.dtype, np.floating):
                raise DatasetFileError(f"Hypersim colour {rgb_path} is {hdr.dtype} {hdr.shape}, "
                                       "expected a float H × W × 3 array")
            image = torch.from_numpy(self.tonemap(hdr.astype(np.float32))).permute(2, 0, 1).float()
        distance = read_h5(depth_path)
        if distance.ndim != 2 or not np.issubdtype(distance.dtype, np.floating):
            raise DatasetFileError(f"Hypersim depth {depth_path} is {distance.dtype} {distance.shape}, "
                                   "expected a float H × W array")
        check_same_size(image, distance, rgb_path, depth_path)
        h, w = distance.shape
        f = HYPERSIM_FOCAL * w / HYPERSIM_WIDTH
        cx, cy = (w - 1) / 2, (h - 1) / 2
        depth = distance_to_depth(torch.from_numpy(distance.astype(np.float32)), f, f, cx, cy)[None]
        return {"image": image, "depth": depth, "name": name, "intrinsics": intrinsics_matrix(f, f, cx, cy)}


class NYUv2LabeledDataset(DepthDataset):
    """NYUv2's labeled set: ``nyu_depth_v2_labeled.mat`` (v7.3, via h5py) and ``splits.mat``.

    ``split`` is ``"train"`` (795, ``trainNdxs``) or ``"test"`` (654, ``testNdxs``), 1-based in
    the file. Images and depths are stored transposed (N × 3 × W × H, N × W × H). For the common
    PNG export (uint16 millimetres) use ``create_dataset("nyuv2", split, format="png", root=...)``,
    a folder dataset with ``depth_scale=0.001`` and NYU intrinsics.
    """

    def __init__(self, root=None, split: str = "test", *, mat_path=None, splits_path=None,
                 transform=None, cap: float | None = 10.0) -> None:
        super().__init__(transform, cap)
        import h5py
        import scipy.io

        if split not in ("train", "test"):
            raise ValueError(f"Invalid NYUv2 split: {split!r} (expected 'train' or 'test')")
        if root is None and (mat_path is None or splits_path is None):
            raise ValueError("NYUv2 needs root=<folder of the download> (or both mat_path= and splits_path=)")
        root = require_root(root, "NYUv2") if root is not None else None
        mat_path = require_file(mat_path or (root / "nyu_depth_v2_labeled.mat"), "NYUv2 labeled .mat")
        splits_path = require_file(splits_path or (root / "splits.mat"), "NYUv2 splits.mat")
        try:
            indices = scipy.io.loadmat(splits_path)[f"{split}Ndxs"].ravel().astype(int) - 1
        except (KeyError, ValueError, TypeError, OSError, EOFError, NotImplementedError,
                scipy.io.matlab.MatReadError) as error:
            raise DatasetFileError(f"Could not read {split}Ndxs from {splits_path}: {error!r}") from error
        self.mat_path = mat_path
        try:
            with h5py.File(mat_path, "r") as f:
                images, depths = f["images"].shape, f["depths"].shape
        except (OSError, KeyError) as error:
            raise DatasetFileError(f"Could not read images/depths from {mat_path}: {error}") from error
        if len(images) != 4 or images[1] != 3 or len(depths) != 3:
            raise DatasetFileError(f"{mat_path}: images {images} and depths {depths}, expected "
                                   "N × 3 × W × H and N × W × H")
        if images[0] != depths[0] or images[2:] != depths[1:]:
            raise DatasetFileError(f"{mat_path}: images {images} and depths {depths} differ in count or "
                                   "size (expected N × 3 × W × H and N × W × H)")
        count = images[0]
        if indices.size and (indices.min() < 0 or indices.max() >= count):
            raise DatasetFileError(f"{splits_path} indexes beyond the {count} frames of {mat_path}")
        self.samples = [int(i) for i in indices]
        self._file = None

    def load(self, index: int) -> dict:
        import h5py

        try:
            if self._file is None:  # opened lazily, once per worker process
                self._file = h5py.File(self.mat_path, "r")
            image = np.asarray(self._file["images"][index]).transpose(0, 2, 1)  # 3 × H × W
            depth = np.asarray(self._file["depths"][index]).T  # H × W
        except (OSError, KeyError) as error:
            raise DatasetFileError(f"Could not read frame {index} from {self.mat_path}: {error}") from error
        scale = image.shape[-1] / 640
        fx, fy, cx, cy = NYU_INTRINSICS
        return {"image": torch.from_numpy(image.astype(np.float32) / 255.0),
                "depth": torch.from_numpy(depth.astype(np.float32))[None], "name": f"nyu_{index:04d}",
                "intrinsics": intrinsics_matrix(fx * scale, fy * scale, cx * scale, cy * scale)}

    def __getstate__(self):
        return {**self.__dict__, "_file": None}
