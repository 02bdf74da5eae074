"""File readers (and the writers the tests and the cache use), each naming the file it fails on."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = ["read_rgb", "read_depth_png", "read_npy_depth", "read_pfm", "write_pfm", "read_h5",
           "require_file", "require_dir", "DatasetFileError", "DatasetFileNotFoundError"]


class DatasetFileError(ValueError):
    """A dataset file is missing or malformed (truncated, wrong dtype, shape or content).

    The message names the file. Missing files and folders raise the subclass
    `DatasetFileNotFoundError`, which is also a ``FileNotFoundError``.
    """


class DatasetFileNotFoundError(DatasetFileError, FileNotFoundError):
    """A dataset file or folder that should be there is not."""


def require_file(path: str | os.PathLike, what: str = "file") -> Path:
    """`path` as a `Path` if it is a file.

    Raises:
        DatasetFileNotFoundError: it is not (the message names it as `what`).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetFileNotFoundError(f"Missing {what}: {path}")
    return path


def require_dir(path: str | os.PathLike, what: str = "folder") -> Path:
    """`path` as a `Path` if it is a folder.

    Raises:
        DatasetFileNotFoundError: it is not (the message names it as `what`).
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetFileNotFoundError(f"Missing {what}: {path}" + (" (a file, not a folder)" if path.exists() else ""))
    return path


def read_rgb(path: str | os.PathLike) -> Tensor:
    """An 8-bit RGB(A)/grey image as a 3 × H × W float tensor in [0, 1]."""
    from PIL import Image

    path = require_file(path, "image")
    try:
        with Image.open(path) as img:
            img.load()
            array = np.asarray(img.convert("RGB"))
    except OSError as error:
        raise DatasetFileError(f"Could not read image {path}: {error}") from error
    return torch.from_numpy(array.copy()).permute(2, 0, 1).float() / 255.0


def read_depth_png(path: str | os.PathLike, scale: float) -> Tensor:
    """A 16-bit PNG depth map times ``scale`` (0.001 for millimetres) as 1 × H × W metres."""
    from PIL import Image

    path = require_file(path, "depth map")
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise DatasetFileError(f"Depth PNG {path} is mode {img.mode!r}, expected 16-bit grey")
            array = np.asarray(img).astype(np.float32)
    except OSError as error:
        raise DatasetFileError(f"Could not read depth PNG {path}: {error}") from error
    return torch.from_numpy(array)[None] * scale


def read_npy_depth(path: str | os.PathLike) -> Tensor:
    """A float .npy depth map (H × W, or 1 × H × W) as 1 × H × W."""
    path = require_file(path, "depth map")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise DatasetFileError(f"Could not read depth array {path}: {error}") from error
    if not np.issubdtype(array.dtype, np.floating):
        raise DatasetFileError(f"Depth array {path} has dtype {array.dtype}, expected a float type")
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise DatasetFileError(f"Depth array {path} has shape {array.shape}, expected H × W")
    return torch.from_numpy(array.astype(np.float32))[None]


def read_pfm(path: str | os.PathLike) -> Tensor:
    """A PFM file as C × H × W float32 (rows stored bottom-up, as the format says)."""
    path = require_file(path, "PFM file")
    with open(path, "rb") as f:  # each malformed part below is reported naming the file
        header = f.readline().rstrip()
        if header not in (b"PF", b"Pf"):
            raise DatasetFileError(f"{path} is not a PFM file (header {header[:8]!r})")
        channels = 3 if header == b"PF" else 1
        dims = re.fullmatch(rb"\s*(\d+)\s+(\d+)\s*", f.readline())
        try:
            scale = float(f.readline())
        except ValueError as error:
            raise DatasetFileError(f"PFM file {path} has a malformed scale line") from error
        if dims is None:
            raise DatasetFileError(f"PFM file {path} has a malformed size line")
        width, height = int(dims.group(1)), int(dims.group(2))
        payload = f.read()
    if len(payload) != width * height * channels * 4:
        raise DatasetFileError(f"PFM file {path} is truncated or padded: {len(payload)} bytes for "
                               f"{height} × {width} × {channels} float32 values")
    data = np.frombuffer(payload, dtype="<f4" if scale < 0 else ">f4")
    image = data.reshape(height, width, channels)[::-1].astype(np.float32)
    return torch.from_numpy(image.copy()).permute(2, 0, 1)


def write_pfm(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an H × W (or H × W × 3) float array as little-endian PFM."""
    array = np.asarray(array, dtype="<f4")
    channels = 3 if array.ndim == 3 else 1
    with open(path, "wb") as f:
        f.write(b"PF\n" if channels == 3 else b"Pf\n")
        f.write(f"{array.shape[1]} {array.shape[0]}\n-1\n".encode())
        f.write(np.ascontiguousarray(array[::-1]).tobytes())


def read_h5(path: str | os.PathLike, key: str = "dataset") -> np.ndarray:
    """The array `key` of the HDF5 file `path`.

    Raises:
        DatasetFileNotFoundError: the file is missing.
        DatasetFileError: it cannot be read or has no `key`.
    """
    import h5py

    path = require_file(path, "HDF5 file")
    try:
        with h5py.File(path, "r") as f:
            if key not in f:
                raise DatasetFileError(f"HDF5 file {path} has no dataset {key!r} (has {list(f.keys())})")
            return np.asarray(f[key])
    except OSError as error:
        raise DatasetFileError(f"Could not read HDF5 file {path}: {error}") from error
