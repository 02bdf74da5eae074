"""Argument checks with torch.optim-style messages, shared by every public constructor."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

__all__ = ["MetaOptimizerFactory", "check_bool", "check_built_meta_optimizer", "check_choice", "check_count",
           "check_meta_optimizer_factory", "check_rate"]


# ``meta_optimizer=``: called with the meta weights' param groups, it builds the meta optimizer.
MetaOptimizerFactory = Callable[[list[dict[str, Any]]], Optimizer]


def check_count(name: str, value: object) -> int:
    """An int ≥ 1 (numpy ints too; bools refused): TypeError for the wrong type, ValueError below 1."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"Invalid {name}: {value!r} (expected an int)")
    if value < 1:
        raise ValueError(f"Invalid {name}: {value}")
    return int(value)


def check_rate(name: str, value: object) -> float:
    """A finite real number ≥ 0, returned as a Python float.

    Python and numpy numbers and one-element real tensors are accepted (torch.optim accepts a
    tensor lr too); anything else is a TypeError showing its ``repr``. NaN and ±inf are refused.
    """
    if isinstance(value, Tensor) and value.numel() == 1 and not value.is_complex() \
            and value.dtype != torch.bool:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"Invalid {name}: {value!r} (expected a real number)")
    value = float(value)
    if not (value >= 0.0 and math.isfinite(value)):
        raise ValueError(f"Invalid {name}: {value}")
    return value


def check_bool(name: str, value: object) -> bool:
    """A bool: TypeError showing the value otherwise (``0``/``1`` are not accepted)."""
    if not isinstance(value, bool):
        raise TypeError(f"Invalid {name}: {value!r} (expected True or False)")
    return value


def check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    """One of ``choices``: ValueError naming them otherwise."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"Invalid {name}: {value!r} (expected one of {choices})")



def check_meta_optimizer_factory(factory: object) -> None:
    """``meta_optimizer=``: None or a factory ``params -> Optimizer`` (not an optimizer instance)."""
    if isinstance(factory, Optimizer):
        raise TypeError(
            f"Invalid meta_optimizer: got an optimizer instance ({type(factory).__name__}); "
            "pass a factory params -> Optimizer, e.g. functools.partial(torch.optim.Adam, lr=1e-3), "
            "which is called on the meta weights"
        )
    if factory is not None and not callable(factory):
        raise TypeError(f"Invalid meta_optimizer: {factory!r} is not callable")


def check_built_meta_optimizer(meta: object, groups: Sequence[Mapping[str, Any]]) -> Optimizer:
    """What the factory returned: an Optimizer over exactly the param groups it was given."""
    if not isinstance(meta, Optimizer):
        raise TypeError(
            f"Invalid meta_optimizer: the factory returned {type(meta).__name__}, not a torch.optim.Optimizer"
        )
    if [[id(p) for p in g["params"]] for g in meta.param_groups] != \
            [[id(p) for p in g["params"]] for g in groups]:
        raise ValueError(
            "Invalid meta_optimizer: the factory must build the optimizer over the param groups it "
            "is given (the meta weights), unchanged"
        )
    return meta
