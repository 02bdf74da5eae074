"""Hypothesis strategies for tensors, parameter lists and meta-learning hyperparameters.

Public so that users can property-test their own loops, as xarray does with its
``xarray.testing.strategies``. Tensors are drawn from a seed and a shape rather than element
by element: that keeps examples fast and still shrinks to small shapes.

>>> from hypothesis import given
>>> from reptile_opt.testing import strategies as rst
>>> @given(params=rst.param_lists(), meta_lr=rst.meta_lrs())
... def test_my_loop(params, meta_lr): ...
"""

from __future__ import annotations

import torch
from hypothesis import strategies as st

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


def shapes(*, max_dims: int = 3, max_side: int = 4) -> st.SearchStrategy[tuple[int, ...]]:
    """Tensor shapes, scalars (``()``) included."""
    return st.lists(st.integers(1, max_side), max_size=max_dims).map(tuple)


def float_dtypes(*, low_precision: bool = False) -> st.SearchStrategy[torch.dtype]:
    """float32 and float64, plus bfloat16 when ``low_precision``."""
    choices = [torch.float32, torch.float64] + ([torch.bfloat16] if low_precision else [])
    return st.sampled_from(choices)


@st.composite
def tensors(
    draw: st.DrawFn,
    shape: tuple[int, ...] | st.SearchStrategy[tuple[int, ...]] | None = None,
    dtype: torch.dtype | st.SearchStrategy[torch.dtype] = torch.float32,
    *,
    scale: float = 1.0,
) -> torch.Tensor:
    """A normal(0, scale²) tensor of the given (or a drawn) shape and dtype."""
    shape = draw(shapes()) if shape is None else shape
    shape = draw(shape) if isinstance(shape, st.SearchStrategy) else shape
    dtype = draw(dtype) if isinstance(dtype, st.SearchStrategy) else dtype
    seed = draw(st.integers(0, 2**32 - 1))
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(shape, generator=generator, dtype=torch.float64) * scale).to(dtype)


@st.composite
def param_lists(
    draw: st.DrawFn,
    *,
    min_size: int = 1,
    max_size: int = 4,
    dtype: torch.dtype | st.SearchStrategy[torch.dtype] = torch.float32,
) -> list[torch.nn.Parameter]:
    """A list of leaf parameters of varied shapes sharing one dtype."""
    dtype = draw(dtype) if isinstance(dtype, st.SearchStrategy) else dtype
    n = draw(st.integers(min_size, max_size))
    return [torch.nn.Parameter(draw(tensors(dtype=dtype))) for _ in range(n)]


def meta_lrs(*, min_value: float = 0.0, max_value: float = 1.0) -> st.SearchStrategy[float]:
    """β in [min_value, max_value]; the ends, 0 and 1, are drawn often."""
    return st.one_of(
        st.sampled_from([v for v in (0.0, 1.0) if min_value <= v <= max_value]),
        st.floats(min_value, max_value, allow_nan=False),
    )


def inner_lrs(*, min_value: float = 1e-4, max_value: float = 0.2) -> st.SearchStrategy[float]:
    return st.floats(min_value, max_value, allow_nan=False)


def inner_steps(*, max_value: int = 5) -> st.SearchStrategy[int]:
    return st.integers(1, max_value)


def inner_optimizer_names() -> st.SearchStrategy[str]:
    """Names accepted by :func:`make_inner_optimizer`."""
    return st.sampled_from(INNER_OPTIMIZERS)


def make_inner_optimizer(name: str, params, lr: float) -> torch.optim.Optimizer:
    """The torch.optim optimizer behind one of :func:`inner_optimizer_names`."""
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr)
    if name == "momentum_sgd":
        return torch.optim.SGD(params, lr=lr, momentum=0.9)
    if name == "adam":
        return torch.optim.Adam(params, lr=lr)
    if name == "adamw":
        return torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    raise ValueError(f"Unknown inner optimizer {name!r}; valid: {INNER_OPTIMIZERS}")
