"""Hypothesis strategies for tensors, parameter lists and meta-learning hyperparameters.

Public so that users can property-test their own loops, as xarray does with its
``xarray.testing.strategies``; they need ``hypothesis`` (the ``testing`` extra:
``pip install ".[testing]"`` from a checkout).
Tensors are drawn from a seed and a shape rather than element by element: that keeps
examples fast and still shrinks to small shapes. A worked example is in docs/testing.md::

    from hypothesis import given
    from reptile_opt.testing import strategies as rst

    @given(params=rst.param_lists(), meta_lr=rst.meta_lrs())
    def test_my_loop(params, meta_lr): ...
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from hypothesis import strategies as st

if TYPE_CHECKING:
    from torch.optim.optimizer import ParamsT

__all__ = [
    "shapes",
    "float_dtypes",
    "tensors",
    "param_lists",
    "meta_lrs",
    "inner_lrs",
    "inner_steps",
    "inner_optimizer_names",
    "make_inner_optimizer",
]

INNER_OPTIMIZERS = ("sgd", "momentum_sgd", "adam", "adamw")

DtypeOrStrategy = torch.dtype | st.SearchStrategy[torch.dtype]
ShapeOrStrategy = tuple[int, ...] | st.SearchStrategy[tuple[int, ...]]


def shapes(*, max_dims: int = 3, max_side: int = 4) -> st.SearchStrategy[tuple[int, ...]]:
    """Tensor shapes of up to ``max_dims`` dimensions of 1 to ``max_side``, scalars (``()``) included."""
    return st.lists(st.integers(1, max_side), max_size=max_dims).map(tuple)


def float_dtypes(*, low_precision: bool = False) -> st.SearchStrategy[torch.dtype]:
    """float32 and float64, plus bfloat16 when ``low_precision``."""
    choices = [torch.float32, torch.float64] + ([torch.bfloat16] if low_precision else [])
    return st.sampled_from(choices)


def tensors(
    shape: ShapeOrStrategy | None = None,
    dtype: DtypeOrStrategy = torch.float32,
    *,
    scale: float = 1.0,
) -> st.SearchStrategy[torch.Tensor]:
    """Normal(0, scale²) tensors of the given shape and dtype, or of ones drawn from strategies.

    ``shape=None`` draws from `shapes()`. Each tensor comes from a drawn seed, so a failing
    example replays exactly.
    """
    return _tensors(shape, dtype, scale)


@st.composite
def _tensors(draw: st.DrawFn, shape: ShapeOrStrategy | None, dtype: DtypeOrStrategy, scale: float) -> torch.Tensor:
    shape = draw(shapes()) if shape is None else shape
    shape = draw(shape) if isinstance(shape, st.SearchStrategy) else shape
    dtype = draw(dtype) if isinstance(dtype, st.SearchStrategy) else dtype
    seed = draw(st.integers(0, 2**32 - 1))
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(shape, generator=generator, dtype=torch.float64) * scale).to(dtype)


def param_lists(
    *,
    min_size: int = 1,
    max_size: int = 4,
    dtype: DtypeOrStrategy = torch.float32,
) -> st.SearchStrategy[list[torch.nn.Parameter]]:
    """Lists of ``min_size`` to ``max_size`` leaf parameters of varied shapes sharing one dtype.

    ``dtype`` may be a strategy (e.g. `float_dtypes()`): one dtype is drawn per list.
    """
    return _param_lists(min_size, max_size, dtype)


@st.composite
def _param_lists(draw: st.DrawFn, min_size: int, max_size: int, dtype: DtypeOrStrategy) -> list[torch.nn.Parameter]:
    dtype = draw(dtype) if isinstance(dtype, st.SearchStrategy) else dtype
    n = draw(st.integers(min_size, max_size))
    return [torch.nn.Parameter(draw(tensors(dtype=dtype))) for _ in range(n)]


def meta_lrs(*, min_value: float = 0.0, max_value: float = 1.0) -> st.SearchStrategy[float]:
    """β in [min_value, max_value]; the ends of [0, 1], the identity and θᴸ, are drawn often."""
    return st.one_of(
        st.sampled_from([v for v in (0.0, 1.0) if min_value <= v <= max_value]),
        st.floats(min_value, max_value, allow_nan=False),
    )


def inner_lrs(*, min_value: float = 1e-4, max_value: float = 0.2) -> st.SearchStrategy[float]:
    """Inner learning rates α in [min_value, max_value]: small enough that a few steps stay finite."""
    return st.floats(min_value, max_value, allow_nan=False)


def inner_steps(*, max_value: int = 5) -> st.SearchStrategy[int]:
    """L, the inner steps per meta-iteration: 1 to ``max_value`` (1 makes Reptile a plain step)."""
    return st.integers(1, max_value)


def inner_optimizer_names() -> st.SearchStrategy[str]:
    """Names that `make_inner_optimizer` builds: ``"sgd"``, ``"momentum_sgd"``, ``"adam"``, ``"adamw"``."""
    return st.sampled_from(INNER_OPTIMIZERS)


def make_inner_optimizer(name: str, params: ParamsT, lr: float) -> torch.optim.Optimizer:
    """The torch.optim optimizer one of `inner_optimizer_names()` stands for, over ``params``.

    ``"momentum_sgd"`` is SGD with momentum 0.9; ``"adamw"`` has weight decay 0.01. An unknown
    name is a ``ValueError`` listing the valid ones.
    """
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr)
    if name == "momentum_sgd":
        return torch.optim.SGD(params, lr=lr, momentum=0.9)
    if name == "adam":
        return torch.optim.Adam(params, lr=lr)
    if name == "adamw":
        return torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    raise ValueError(f"Unknown inner optimizer {name!r}; valid: {INNER_OPTIMIZERS}")
