"""Datasets: ``create_dataset(name, split, **kwargs)`` over a registry, timm style.

Names: ``nyuv2``, ``hypersim``, ``replica`` and ``hm3d`` (SimSIN renders), ``va``, ``folder``,
and ``synthetic/<preset>`` for the procedural presets (no download).
"""

from __future__ import annotations

from collections.abc import Callable

from torch.utils.data import Dataset

from .datasets import (
    NYU_INTRINSICS,
    DepthDataset,
    FolderDataset,
    HypersimDataset,
    NYUv2LabeledDataset,
    SimSINDataset,
    VADataset,
)
from .synthetic import PRESETS, SyntheticDataset

__all__ = ["create_dataset", "register_dataset", "list_datasets", "DepthDataset", "FolderDataset",
           "HypersimDataset", "NYUv2LabeledDataset", "SimSINDataset", "VADataset", "SyntheticDataset"]

_REGISTRY: dict[str, Callable[..., Dataset]] = {}


def register_dataset(name: str) -> Callable[[Callable[..., Dataset]], Callable[..., Dataset]]:
    """A decorator registering a dataset factory under `name` for `create_dataset` and configs'
    `data.train`/`data.test`; the factory is called as `factory(split, **kwargs)`.

    Raises:
        ValueError: `name` is already registered.
    """
    def decorate(factory: Callable[..., Dataset]) -> Callable[..., Dataset]:
        if name in _REGISTRY:
            raise ValueError(f"Dataset {name!r} is already registered")
        _REGISTRY[name] = factory
        return factory

    return decorate


def list_datasets() -> list[str]:
    """The names `create_dataset` accepts, sorted."""
    return sorted(_REGISTRY)


def create_dataset(name: str, split: str, **kwargs) -> Dataset:
    """The dataset ``name``'s ``split``; kwargs go to its loader (``root=``, ``transform=``, ...).

    The names (``list_datasets()``): ``nyuv2`` (the labelled ``.mat``, or ``format="png"``),
    ``hypersim``, ``replica`` and ``hm3d`` (SimSIN renders; ``split_file=`` required), ``va``,
    ``folder`` (``rgb/`` and ``depth/`` folders of your own), and the procedural presets
    ``synthetic/nyu``, ``synthetic/hypersim``, ``synthetic/replica``, ``synthetic/hm3d`` and
    ``synthetic/va`` (no download). A name registered with ``register_dataset`` works too. Each
    loader's on-disk layout: docs/datasets.md.

    Raises:
        ValueError: ``name`` is not registered (the message lists the valid names).
    """
    if name not in _REGISTRY:
        raise ValueError(f"Unknown dataset {name!r}; valid names: {list_datasets()}")
    return _REGISTRY[name](split, **kwargs)


@register_dataset("nyuv2")
def _nyuv2(split: str, *, format: str = "mat", **kwargs) -> Dataset:
    if format == "mat":
        return NYUv2LabeledDataset(split=split, **kwargs)
    if format == "png":  # the common export: uint16 millimetres in rgb/ and depth/ folders
        kwargs.setdefault("depth_scale", 0.001)
        kwargs.setdefault("intrinsics", NYU_INTRINSICS)
        kwargs.setdefault("cap", 10.0)
        return FolderDataset(split=split, **kwargs)
    raise ValueError(f"Invalid NYUv2 format: {format!r} (expected 'mat' or 'png')")


@register_dataset("hypersim")
def _hypersim(split: str, **kwargs) -> Dataset:
    return HypersimDataset(split=split, **kwargs)


@register_dataset("replica")
@register_dataset("hm3d")
def _simsin(split: str, *, root=None, split_file=None, **kwargs) -> Dataset:
    # SimSIN has no official split: the caller's list file (the DistDepth release's) defines it.
    if split_file is None:
        raise ValueError(f"SimSIN (replica/hm3d) needs split_file=<list of frames for split {split!r}>")
    return SimSINDataset(root, split_file, **kwargs)


@register_dataset("va")
def _va(split: str, **kwargs) -> Dataset:
    if split != "test":
        raise ValueError(f"VA is test only; got split {split!r}")
    return VADataset(**kwargs)


@register_dataset("folder")
def _folder(split: str, **kwargs) -> Dataset:
    return FolderDataset(split=split, **kwargs)


for _preset in PRESETS:
    register_dataset(f"synthetic/{_preset}")(
        lambda split, _p=_preset, **kwargs: SyntheticDataset(_p, split, **kwargs))
