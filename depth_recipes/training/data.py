"""The datasets of a run, the order of every epoch, and the one collate of the package.

The data order of an epoch is a permutation drawn from (seed, stage, epoch), so resuming needs
only the position in it: no loader state is saved.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler

from ..data import create_dataset
from ..data.io import DatasetFileError
from ..data.transforms import Resize
from ..recipes.config import ConfigError, RecipeConfig

__all__ = ["BATCH_KEYS", "collate", "create_train_dataset", "create_test_dataset", "median_depth", "EpochOrder",
           "epoch_loader"]

BATCH_KEYS = ("image", "depth", "valid", "intrinsics")  # the tensors a batch stacks (names and poses stay out)
"""The tensors `collate` stacks into a batch (names and poses stay out)."""


def collate(items: list[dict]) -> dict:
    """A batch of dataset items: each of ``BATCH_KEYS`` the items have, stacked."""
    return {key: torch.stack([item[key] for item in items]) for key in BATCH_KEYS if key in items[0]}


def _dataset_kwargs(config: RecipeConfig, name: str) -> dict[str, Any]:
    kwargs = dict(config.data.options.get(name, {}))
    if name.startswith("synthetic/"):
        kwargs.setdefault("size", tuple(config.data.size))
        kwargs.setdefault("seed", 0)  # the dataset's own seed, not the run's: data stay fixed
    return kwargs


def _limit(dataset: Dataset, limit: int | None) -> Dataset:
    if limit is None or limit >= len(dataset):
        return dataset
    return torch.utils.data.Subset(dataset, range(limit))


def _create(name: str, split: str, kwargs: dict[str, Any]) -> Dataset:
    """``create_dataset``, its complaints about the config's options (``data.options``, a missing
    ``root``) as a ConfigError; a dataset file that cannot be read stays a DatasetFileError."""
    try:
        return create_dataset(name, split, **kwargs)
    except DatasetFileError:
        raise
    except (TypeError, ValueError) as error:  # TypeError: an option the loader does not take
        raise ConfigError(f"Dataset {name} ({split}): {str(error).splitlines()[0]}") from error


def create_train_dataset(config: RecipeConfig) -> Dataset:
    """The training set of `config` (`data.train`, at most `data.train_limit` items): real datasets resized
    to `data.size`; Hypersim's train and val partitions together, as the paper trains on.
    """
    name = config.data.train
    kwargs = _dataset_kwargs(config, name)
    if not name.startswith("synthetic/"):
        kwargs.setdefault("transform", Resize(tuple(config.data.size)))
    if name == "hypersim":  # the paper's ~67K training images are Hypersim's train + val partitions
        dataset: Dataset = ConcatDataset([_create(name, split, kwargs) for split in ("train", "val")])
    else:
        dataset = _create(name, "train", kwargs)
    return _limit(dataset, config.data.train_limit)


def create_test_dataset(config: RecipeConfig, name: str) -> Dataset:
    """The test set `name` of `config` (split `data.test_split`, at most `data.test_limit` items); real
    test sets keep their native resolution (predictions are resized to the ground truth).
    """
    # Real test sets keep their native resolution: the prediction is resized to the ground truth.
    split = config.data.test_split
    return _limit(_create(name, split, _dataset_kwargs(config, name)), config.data.test_limit)


def median_depth(dataset: Dataset, samples: int = 256) -> float:
    """The median valid depth over ``samples`` images of a fixed permutation (no global RNG)."""
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0))[:samples]
    depths = [sample["depth"][sample["valid"]] for sample in map(dataset.__getitem__, order.tolist())]
    return float(torch.cat(depths).median())


class EpochOrder(Sampler[int]):
    """A permutation drawn from ``seed``, served from ``start`` to ``stop`` (resuming mid-epoch).

    Under torch.distributed each of ``world`` ranks takes every ``world``-th index of it
    (DistributedSampler's sharding, without padding), so the epoch seeds the order as
    ``set_epoch`` would.
    """

    def __init__(self, n: int, seed: int, start: int = 0, stop: int | None = None, *, rank: int = 0,
                 world: int = 1) -> None:
        order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
        self.order = order[rank::world][: n // world][start:stop].tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.order)

    def __len__(self) -> int:
        return len(self.order)


def _seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32  # DataLoader seeds each worker from its generator
    random.seed(seed)
    np.random.seed(seed)


def epoch_loader(dataset: Dataset, order: EpochOrder, batch_size: int, *, num_workers: int, worker_seed: int,
                 pin_memory: bool) -> DataLoader:
    """Whole batches of ``order``; workers seeded from ``worker_seed`` (the same run, the same data)."""
    return DataLoader(dataset, batch_size=batch_size, sampler=order, drop_last=True, num_workers=num_workers,
                      collate_fn=collate, worker_init_fn=_seed_worker,
                      generator=torch.Generator().manual_seed(worker_seed), persistent_workers=False,
                      pin_memory=pin_memory)
