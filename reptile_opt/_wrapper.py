"""Shared plumbing for optimizers that wrap an inner ``torch.optim.Optimizer``."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from torch.optim import Optimizer

from ._compile import eager, install_compile_support

__all__ = ["WrappedOptimizer", "check_inner", "wrapped_chain"]


def check_inner(inner: object) -> None:
    if not isinstance(inner, Optimizer):
        raise TypeError(
            f"Invalid inner optimizer: expected a torch.optim.Optimizer, got {type(inner).__name__}"
        )


def wrapped_chain(optimizer: Optimizer) -> Iterator[Optimizer]:
    """``optimizer``, the optimizer it wraps, the one that wraps, ... down to a plain one."""
    while True:
        yield optimizer
        if not isinstance(optimizer, WrappedOptimizer):
            return
        optimizer = optimizer.inner


class WrappedOptimizer(Optimizer):
    """An Optimizer whose ``param_groups`` and ``state`` *are* those of ``inner``.

    Sharing the group dicts means an ``LRScheduler`` or a user editing ``opt.param_groups``
    acts on the inner optimizer, and tools that walk ``opt.state`` see the inner state.
    Subclasses implement ``step`` and a ``_state()``/``_load_state(state_dict)`` pair; this
    class runs the base class's state_dict hooks around them.
    """

    def __init__(self, inner: Optimizer) -> None:
        check_inner(inner)
        install_compile_support(type(self))
        self.inner = inner
        super().__init__(inner.param_groups, inner.defaults)
        self.param_groups = inner.param_groups
        self.state = inner.state

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        # Optimizer.__init__ calls this for the inner optimizer's own groups; those are already
        # in place. Later calls add the group to the inner optimizer.
        if not any(param_group is g for g in self.inner.param_groups):
            self.inner.add_param_group(param_group)

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.inner.zero_grad(set_to_none=set_to_none)

    @eager
    def state_dict(self) -> dict[str, Any]:
        for pre_hook in self._optimizer_state_dict_pre_hooks.values():
            pre_hook(self)
        state_dict = self._state()
        for post_hook in self._optimizer_state_dict_post_hooks.values():
            result = post_hook(self, state_dict)
            if result is not None:
                state_dict = result
        return state_dict

    @eager
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state_dict = dict(state_dict)
        for pre_hook in self._optimizer_load_state_dict_pre_hooks.values():
            result = pre_hook(self, state_dict)
            if result is not None:
                state_dict = result
        self._load_state(state_dict)
        # torch.optim's load_state_dict gives the inner optimizer new group dicts and a new state
        # dict; share those, so schedulers and tools acting on this optimizer still reach them.
        self.param_groups = self.inner.param_groups
        self.state = self.inner.state
        for post_hook in self._optimizer_load_state_dict_post_hooks.values():
            post_hook(self)

    @staticmethod
    def _require_keys(state_dict: dict[str, Any], keys: tuple[str, ...], owner: str) -> None:
        missing = [k for k in keys if k not in state_dict]
        if missing:
            raise ValueError(f"Invalid {owner} state_dict: missing keys {missing}")

    def __getstate__(self) -> dict[str, Any]:
        # All of it, not only Optimizer's three keys: the inner optimizer, meta weights and
        # counters are this optimizer's state. Pickling keeps param_groups shared with inner's.
        return dict(self.__dict__)

    def __setstate__(self, state: dict[str, Any]) -> None:
        install_compile_support(type(self))  # unpickled in a process that built none yet
        super().__setstate__(state)  # restores hook dicts and re-patches step, as torch.optim does
