"""torch.compile support, installed when the first wrapper optimizer is built.

A few methods must run eagerly under ``torch.compile``: Dynamo drops attribute writes on
Optimizer subclasses (pytorch/pytorch#171590), which would lose the step counters, the meta
weights' layout and new param groups. ``torch.compiler.disable`` imports ``torch._dynamo``
(about a second of start-up), so the methods are only marked at class definition and wrapped
the first time an instance is built: ``import reptile_opt`` stays free of Dynamo, and by the
time anything is compiled the wrapping is in place. (torch.optim's own ``step`` imports Dynamo
too, so building the optimizer costs nothing a training loop would not pay anyway.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import torch

__all__ = ["eager", "install_compile_support"]

F = TypeVar("F", bound=Callable[..., Any])
_MARK = "_reptile_opt_eager"
_INSTALLED = "_reptile_opt_compile_support"


def eager(fn: F) -> F:
    """Mark a method to run eagerly under ``torch.compile`` (a graph break around it)."""
    setattr(fn, _MARK, True)
    return fn


def install_compile_support(cls: type) -> None:
    """Wrap the marked methods of ``cls`` and its bases in ``torch.compiler.disable``, once each."""
    for klass in cls.__mro__:
        if klass.__dict__.get(_INSTALLED):
            continue
        marked = {name: attr for name, attr in vars(klass).items() if getattr(attr, _MARK, False)}
        if not marked:  # torch.optim.Optimizer, object, a user's subclass: left as they are
            continue
        for name, attr in marked.items():
            setattr(klass, name, torch.compiler.disable(attr))  # type: ignore[no-untyped-call]  # torch: unannotated
        setattr(klass, _INSTALLED, True)
