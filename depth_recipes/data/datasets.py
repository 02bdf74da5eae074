"""Loaders for the paper's datasets, in their on-disk formats (see DATASETS.md).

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
from .io import DatasetFileError, read_depth_png, read_h5, read_npy_depth, read_pfm, read_rgb, require_file

__all__ = ["DepthDataset", "FolderDataset", "SimSINDataset", "VADataset", "HypersimDataset",
           "NYUv2LabeledDataset", "NYU_INTRINSICS", "intrinsics_matrix"]

NYU_INTRINSICS = (518.857901, 519.469611, 325.582449, 253.736166)  # fx, fy, cx, cy at 640 × 480
HYPERSIM_FOCAL, HYPERSIM_WIDTH = 886.81, 1024


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> Tensor:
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
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{dataset} root not found: {root}")
    return root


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
    taken as metres times ``depth_scale``. Intrinsics: ``intrinsics=(fx, fy, cx, cy)`` in pixels,
    or an ``intrinsics.txt`` in the root holding those four numbers; by default a 60° horizontal
    field of view. ``split`` picks the subfolder ``root/<split>`` when there is one.
    """

    IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
    DEPTH_SUFFIXES = (".png", ".npy", ".pfm")

    def __init__(self, root, split: str | None = None, *, depth_scale: float = 1.0,
                 intrinsics: tuple[float, float, float, float] | None = None, transform=None,
                 cap: float | None = None) -> None:
        super().__init__(transform, cap)
        root = require_root(root, "folder dataset")
        if split is not None and (root / split).is_dir():
            root = root / split
        rgb_dir, depth_dir = root / "rgb", root / "depth"
        for d in (rgb_dir, depth_dir):
            if not d.is_dir():
                raise FileNotFoundError(f"Folder dataset is missing the folder {d}")
        depth_by_stem = {p.stem: p for p in sorted(depth_dir.iterdir()) if p.suffix in self.DEPTH_SUFFIXES}
        self.samples = []
        for image in sorted(rgb_dir.iterdir()):
            if image.suffix.lower() not in self.IMAGE_SUFFIXES:
                continue
            if image.stem not in depth_by_stem:
                raise FileNotFoundError(f"Missing depth map for {image}: expected {depth_dir / image.stem}"
                                        f"{{{','.join(self.DEPTH_SUFFIXES)}}}")
            self.samples.append((image, depth_by_stem[image.stem]))
        if not self.samples:
            raise FileNotFoundError(f"Folder dataset {rgb_dir} holds no images")
        self.depth_scale = depth_scale
        if intrinsics is None and (root / "intrinsics.txt").is_file():
            values = (root / "intrinsics.txt").read_text().split()
            if len(values) != 4:
                raise DatasetFileError(f"{root / 'intrinsics.txt'} must hold fx fy cx cy, got {values}")
            intrinsics = tuple(float(v) for v in values)
        self.intrinsics = intrinsics

    def load(self, sample) -> dict:
        image_path, depth_path = sample
        image = read_rgb(image_path)
        if depth_path.suffix == ".png":
            depth = read_depth_png(depth_path, self.depth_scale)
        elif depth_path.suffix == ".npy":
            depth = read_npy_depth(depth_path) * self.depth_scale
        else:
            depth = read_pfm(depth_path)[:1] * self.depth_scale
        h, w = image.shape[-2:]
        if depth.shape[-2:] != (h, w):
            raise DatasetFileError(f"Depth map {depth_path} is {tuple(depth.shape[-2:])}, image is {(h, w)}")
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
        h, w = image.shape[-2:]
        return {"image": image, "depth": depth, "name": name,
                "intrinsics": distdepth_intrinsics(h, w)}


class VADataset(DepthDataset):
    """VA (test only): ``VA/camera_<c>/<frame:08d>.png`` and
    ``VA/gt_depth_rectify/cam<c>_frame<frame:04d>.depth.pfm``.

    ``list_file`` (``VA_left_all.txt``) holds one image path per line, relative to ``VA/``
    (e.g. ``camera_0/00000000.png``). Intrinsics as SimSIN.
    """

    def __init__(self, root, list_file=None, *, transform=None, cap: float | None = 10.0) -> None:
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
        h, w = image.shape[-2:]
        if depth.shape[-2:] != (h, w):
            raise DatasetFileError(f"VA depth {depth_path} is {tuple(depth.shape[-2:])}, image is {(h, w)}")
        return {"image": image, "depth": depth, "name": name,
                "intrinsics": distdepth_intrinsics(h, w)}


class HypersimDataset(DepthDataset):
    """Hypersim: tone-mapped jpg (or HDR hdf5) and ``depth_meters.hdf5`` distances → planar depth.

    ``split_csv`` is ``metadata_images_split_scene_v1.csv``; rows with
    ``included_in_public_release`` true and ``split_partition_name == split`` are used.
    """

    def __init__(self, root, split: str = "train", *, split_csv=None, rgb: str = "tonemap",
                 transform=None, cap: float | None = 20.0) -> None:
        super().__init__(transform, cap)
        if rgb not in ("tonemap", "hdf5"):
            raise ValueError(f"Invalid rgb: {rgb!r} (expected 'tonemap' or 'hdf5')")
        root = require_root(root, "Hypersim")
        split_csv = require_file(split_csv or root / "metadata_images_split_scene_v1.csv", "Hypersim split CSV")
        self.rgb = rgb
        self.samples = []
        with open(split_csv, newline="") as f:
            reader = csv.DictReader(f)
            needed = {"scene_name", "camera_name", "frame_id", "included_in_public_release",
                      "split_partition_name"}
            if reader.fieldnames is None or not needed <= set(reader.fieldnames):
                raise DatasetFileError(f"{split_csv} lacks the columns {sorted(needed)}")
            for row in reader:
                if row["included_in_public_release"].strip().lower() != "true":
                    continue
                if row["split_partition_name"] != split:
                    continue
                scene, cam, frame = row["scene_name"], row["camera_name"], int(row["frame_id"])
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
            image = torch.from_numpy(self.tonemap(read_h5(rgb_path).astype(np.float32))).permute(2, 0, 1).float()
        distance = read_h5(depth_path)
        if distance.ndim != 2 or not np.issubdtype(distance.dtype, np.floating):
            raise DatasetFileError(f"Hypersim depth {depth_path} is {distance.dtype} {distance.shape}, "
                                   "expected a float H × W array")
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
        root = Path(root) if root is not None else None
        mat_path = require_file(mat_path or (root / "nyu_depth_v2_labeled.mat"), "NYUv2 labeled .mat")
        splits_path = require_file(splits_path or (root / "splits.mat"), "NYUv2 splits.mat")
        try:
            indices = scipy.io.loadmat(splits_path)[f"{split}Ndxs"].ravel().astype(int) - 1
        except (KeyError, ValueError, OSError) as error:
            raise DatasetFileError(f"Could not read {split}Ndxs from {splits_path}: {error}") from error
        self.mat_path = mat_path
        try:
            with h5py.File(mat_path, "r") as f:
                count = f["images"].shape[0]
                if f["depths"].shape[0] != count:
                    raise DatasetFileError(f"{mat_path}: {count} images but {f['depths'].shape[0]} depths")
        except (OSError, KeyError) as error:
            raise DatasetFileError(f"Could not read images/depths from {mat_path}: {error}") from error
        if indices.size and (indices.min() < 0 or indices.max() >= count):
            raise DatasetFileError(f"{splits_path} indexes beyond the {count} frames of {mat_path}")
        self.samples = [int(i) for i in indices]
        self._file = None

    def load(self, index: int) -> dict:
        import h5py

        if self._file is None:  # opened lazily, once per worker process
            self._file = h5py.File(self.mat_path, "r")
        image = np.asarray(self._file["images"][index]).transpose(0, 2, 1)  # 3 × H × W
        depth = np.asarray(self._file["depths"][index]).T  # H × W
        scale = image.shape[-1] / 640
        fx, fy, cx, cy = NYU_INTRINSICS
        return {"image": torch.from_numpy(image.astype(np.float32) / 255.0),
                "depth": torch.from_numpy(depth.astype(np.float32))[None], "name": f"nyu_{index:04d}",
                "intrinsics": intrinsics_matrix(fx * scale, fy * scale, cx * scale, cy * scale)}

    def __getstate__(self):
        return {**self.__dict__, "_file": None}
