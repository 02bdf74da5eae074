"""The contract every optimizer wrapper of reptile_opt keeps (docs/reptile_optimizer.md, "The
wrapper contract"): shared param groups, adopted new groups, one non-finite policy whose outcome
the caller can read, buffers put back on a skip, and a versioned state dict checked in full
before anything changes."""

from __future__ import annotations

import enum
import numbers
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from ._checks import check_bool, check_choice, check_count
from ._compile import eager, install_compile_support
from ._tensors import copy_, poisoned_state
from .errors import NonFiniteError
from .functional import all_finite

__all__ = ["STATE_VERSION", "StepOutcome", "WrappedOptimizer", "WrapperState", "check_header", "check_inner",
           "check_saved_count", "check_saved_optimizer", "wrapped_chain"]

# The version of every wrapper's state_dict format; load_state_dict reads this one only.
STATE_VERSION = 1
NONFINITE_POLICIES = ("raise", "skip")
HEADER = "reptile_opt"  # the first param group's entry holding the wrapper's own state
PREFIX = "reptile_opt."  # a parameter's entries that are the wrapper's, not the inner optimizer's
META_PREFIX = PREFIX + "meta."  # ... of the meta optimizer
META_GROUP = PREFIX + "meta_group"  # a group's meta optimizer options


@dataclass
class WrapperState:
    """A wrapper's own state, beside its inner optimizer's."""

    header: dict[str, Any]  # counters, hyperparameters, types: the first group's "reptile_opt"
    per_param: list[dict[str, Any]]  # tensors kept per parameter, in the inner optimizer's order
    meta: dict[str, Any] | None = None  # the meta optimizer's state_dict, if the wrapper has one


class StepOutcome(str, enum.Enum):
    """What the last ``step()`` of a wrapper did (``opt.last_outcome``)."""

    ACCUMULATING = "accumulating"  # counted inside the window or meta-iteration: no wrapper update yet
    STEPPED = "stepped"  # the wrapper's update was taken (the meta step, the window's inner step)
    SKIPPED = "skipped"  # the update met non-finite values and was skipped (on_nonfinite="skip")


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


def check_saved_count(state_dict: dict[str, Any], key: str, owner: str, minimum: int = 0) -> int:
    """``state_dict[key]``, an int ≥ ``minimum`` (bools refused), or a ValueError naming it."""
    value = state_dict[key]
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"Invalid {owner} state_dict: {key} {value!r} is not an int ≥ {minimum}")
    return int(value)


def check_header(state_dict: object, owner: str, keys: Sequence[str]) -> None:
    """A state_dict (or a wrapper's header) of ``owner``'s kind and this version, holding ``keys``;
    else one line naming the field."""
    if not isinstance(state_dict, dict):
        raise ValueError(f"Invalid {owner} state_dict: not a reptile_opt state_dict (no 'kind')")
    kind = state_dict.get("kind")
    if kind != owner:
        what = f"a {kind}'s" if isinstance(kind, str) else "not a reptile_opt state_dict (no 'kind')"
        raise ValueError(f"Invalid {owner} state_dict: kind: it is {what}")
    version = state_dict.get("version")
    if version != STATE_VERSION:
        raise ValueError(f"Invalid {owner} state_dict: version {version!r}; this reptile_opt reads "
                         f"version {STATE_VERSION}")
    missing = [k for k in keys if k not in state_dict]
    if missing:
        raise ValueError(f"Invalid {owner} state_dict: missing keys {missing}")


def materialize_state(optimizer: Optimizer) -> bool:
    """Give an optimizer without state the structure of its state, as ``torch.distributed.checkpoint``
    does (``_init_optim_state``): one step with zero gradients at lr 0, without hooks. True when it
    now holds such placeholder state, which the wrapper drops before its next real step.

    So a state_dict has the same keys before the first step as after it, and a fresh optimizer's
    state_dict is a complete template for DCP to load a checkpoint into (DCP skips, silently, what
    its template lacks). An optimizer whose step needs a closure (LBFGS) is left as it is.
    """
    params = [p for g in optimizer.param_groups for p in g["params"]]
    if any(optimizer.state.values()) or not params or type(optimizer).__name__ == "ZeroRedundancyOptimizer":
        return False
    grads = [p.grad for p in params]
    lrs = [g.get("lr") for g in optimizer.param_groups]
    with torch.no_grad():
        for p in params:
            p.grad = torch.zeros_like(p) if p.requires_grad else None
        for group in optimizer.param_groups:
            if "lr" in group:
                group["lr"] = torch.tensor(0.0) if isinstance(group["lr"], Tensor) else 0.0
        try:
            step = type(optimizer).step
            getattr(step, "__wrapped__", step)(optimizer)  # torch's step wrapper runs the hooks: not for this
        except (TypeError, RuntimeError):  # a step that needs a closure: no structure to give
            return False
        finally:
            for group, lr in zip(optimizer.param_groups, lrs, strict=True):
                if lr is not None:
                    group["lr"] = lr
            for p, g in zip(params, grads, strict=True):
                p.grad = g
    return any(optimizer.state.values())


def check_saved_optimizer(saved: Any, optimizer: Optimizer, key: str, owner: str) -> None:
    """``saved`` is an optimizer state_dict with ``optimizer``'s param group sizes."""
    groups = saved.get("param_groups") if isinstance(saved, dict) else None
    if not isinstance(groups, list) or "state" not in saved or \
            not all(isinstance(g, dict) and isinstance(g.get("params"), list) for g in groups):
        raise ValueError(f"Invalid {owner} state_dict: {key} is not an optimizer state_dict")
    saved_sizes = [len(g["params"]) for g in groups]
    sizes = [len(g["params"]) for g in optimizer.param_groups]
    if saved_sizes != sizes:
        raise ValueError(f"Invalid {owner} state_dict: {key} param group sizes {saved_sizes} do not match "
                         f"this optimizer's {sizes}")


class WrappedOptimizer(Optimizer):
    """An Optimizer whose ``param_groups`` and ``state`` *are* those of ``inner``.

    Sharing the group dicts means an ``LRScheduler`` or a user editing ``opt.param_groups``
    acts on the inner optimizer, and tools that walk ``opt.state`` see the inner state. On top,
    every wrapper keeps one contract:

    * **Param groups**: ``add_param_group`` (on the wrapper or on ``inner``) is adopted by
      whatever the wrapper keeps per group (meta weights, the meta optimizer's groups).
    * **Non-finite policy**: ``on_nonfinite="raise"`` raises ``NonFiniteError``; ``"skip"``
      drops the update, counts it in ``skipped_steps``, and after ``max_consecutive_skips``
      skips in a row raises. Either way the weights, the inner state and, given ``module=``,
      the module's buffers are put back as they were before the bad update began.
    * **Outcome**: ``last_outcome`` says what the last ``step()`` did (a ``StepOutcome``).
    * **State**: ``state_dict()`` is laid out as torch.optim's and carries ``"kind"`` and
      ``"version"`` (see the layout below); ``load_state_dict`` refuses another kind, another
      version, other hyperparameters that fix the trajectory (``inner_steps``,
      ``accumulation_steps``) and another parameter layout, in one line naming the field,
      before anything changes.

    Subclasses implement ``step``, ``_state()`` (a ``WrapperState``), ``_check_state(own)`` and
    ``_load_state(own)``, call ``_before_inner_step()`` / ``_after_inner_step()`` around the
    inner optimizer's step and ``_stepped()`` / ``_skip_or_raise(...)`` after their update, and,
    where they keep something per param group, implement ``_adopt_group(index, group)``.
    """

    STATE_KEYS: ClassVar[tuple[str, ...]] = ()  # the subclass's own keys in the state_dict's header
    UPDATE: ClassVar[str] = "step"  # what the wrapper's update is called in messages
    inner: Optimizer

    def __init__(self, inner: Optimizer, *, on_nonfinite: str = "raise", check_finite: bool = True,
                 max_consecutive_skips: int = 10, module: nn.Module | None = None) -> None:
        check_inner(inner)
        check_choice("on_nonfinite", on_nonfinite, NONFINITE_POLICIES)
        check_bool("check_finite", check_finite)
        max_consecutive_skips = check_count("max_consecutive_skips", max_consecutive_skips)
        if on_nonfinite == "skip" and not check_finite:
            raise ValueError("Invalid on_nonfinite: 'skip' needs check_finite=True")
        if check_finite and any(p.is_meta for group in inner.param_groups for p in group["params"]):
            # their values cannot be read, so not checked: refused before anything changes
            raise ValueError(f"{type(self).__name__}: parameters on the meta device (shapes without data) cannot "
                             "be checked for non-finite values; materialize them first (module.to_empty(device=...) "
                             "and initialize), or pass check_finite=False")
        if module is not None and not isinstance(module, nn.Module):
            raise TypeError(f"Invalid module: expected a torch.nn.Module, got {type(module).__name__}")
        install_compile_support(type(self))
        self.inner = inner
        self.on_nonfinite = on_nonfinite
        self.check_finite = check_finite
        self.max_consecutive_skips = max_consecutive_skips
        self.module = module
        self.skipped_steps = 0
        self.last_outcome: StepOutcome | None = None
        self._consecutive_skips = 0
        self._saved_buffers: list[Tensor] | None = None
        self._adopted_groups = len(inner.param_groups)
        self._stale_state: list[int] = []  # parameters whose inner state the next inner step drops
        super().__init__(inner.param_groups, inner.defaults)
        self.param_groups = inner.param_groups
        self.state = inner.state
        self._save_buffers()
        self._inner_fresh = False  # the inner state holds placeholders (materialize_state), dropped at the next step

    # --- param groups ----------------------------------------------------------------------

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a param group to the inner optimizer, and adopt it (its meta weights, meta group)."""
        if any(param_group is g for g in self.inner.param_groups):
            return  # Optimizer.__init__ adding the inner optimizer's own groups: already in place
        self.inner.add_param_group(param_group)
        self._adopt_new_groups()

    def _adopt_new_groups(self) -> None:
        """Adopt the groups added since the last look (through ``inner.add_param_group`` too)."""
        groups = self.inner.param_groups
        if self.param_groups is not groups:  # the inner optimizer was reloaded on its own
            self.param_groups, self.state = groups, self.inner.state
        if len(groups) < self._adopted_groups:
            raise RuntimeError(f"{type(self).__name__}: the inner optimizer has {len(groups)} param groups, "
                               f"but {self._adopted_groups} were adopted; param groups cannot be removed")
        while self._adopted_groups < len(groups):
            self._adopt_group(self._adopted_groups, groups[self._adopted_groups])
            self._adopted_groups += 1

    def _adopt_group(self, index: int, group: dict[str, Any]) -> None:
        """Keep what the wrapper keeps per group for a new one (nothing, by default)."""

    def _params(self) -> list[Tensor]:
        return [p for group in self.inner.param_groups for p in group["params"]]

    # The inner optimizer's state keeps its keys between steps (see materialize_state): placeholder
    # state and poisoned entries (after a skip) are dropped right before the next inner step.

    @eager
    def _before_inner_step(self) -> None:
        if self._inner_fresh:
            self.inner.state.clear()
            self._inner_fresh = False
            self._stale_state = []
        elif self._stale_state:
            params = self._params()
            for index in self._stale_state:
                self.inner.state.pop(params[index], None)
            self._stale_state = []

    @eager
    def _after_inner_step(self) -> None:
        # A stateless inner optimizer (SGD without momentum) gets an empty entry per parameter:
        # DCP's get_optimizer_state_dict steps an optimizer that shows no state, which would
        # count an inner step of this one.
        if not self.inner.state and type(self.inner).__name__ != "ZeroRedundancyOptimizer":
            for p in self._params():
                self.inner.state[p] = {}

    def _materialize(self) -> None:
        """Placeholder state where a sub-optimizer has none yet, so state_dict's keys never change."""
        if materialize_state(self.inner):
            self._inner_fresh = True

    def _drop_poisoned_inner_state(self) -> None:
        """Inner state holding NaN/inf: zeroed now, dropped before the next inner step (so those
        parameters start the inner optimizer afresh, and a state_dict taken in between keeps its keys)."""
        self._stale_state = sorted(set(self._stale_state) | set(poisoned_state(self.inner, self._params())))

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.inner.zero_grad(set_to_none=set_to_none)

    # --- the non-finite policy -------------------------------------------------------------

    def _buffers(self) -> list[Tensor]:
        return [] if self.module is None else list(self.module.buffers())

    def _save_buffers(self) -> None:
        """The module's buffers as the next update begins: what a skip puts back."""
        buffers = self._buffers()
        saved = self._saved_buffers
        if saved is not None and len(saved) == len(buffers) and all(
                s.shape == b.shape and s.dtype == b.dtype and s.device == b.device
                for s, b in zip(saved, buffers, strict=True)):
            with torch.no_grad():
                copy_(saved, buffers, foreach=False)
        else:  # the first time, or after model.to(): new copies
            self._saved_buffers = [b.detach().clone() for b in buffers]

    @eager
    def _buffers_finite(self) -> bool:
        return all_finite([b for b in self._buffers() if b.is_floating_point()])

    @eager
    def _skip_or_raise(self, what: str, count: int, restored: str) -> None:
        """After a bad update: put the buffers back, then count a skip or raise NonFiniteError.

        ``count`` is the number of updates taken so far; ``restored`` says what the subclass
        has already put back."""
        buffers = self._buffers()
        if buffers and self._saved_buffers is not None:
            with torch.no_grad():
                copy_(buffers, self._saved_buffers, foreach=False)
            restored += ", and the module's buffers were put back"
        if self.on_nonfinite == "skip" and self._consecutive_skips < self.max_consecutive_skips:
            self.skipped_steps += 1
            self._consecutive_skips += 1
            self.last_outcome = StepOutcome.SKIPPED
            return
        limit = ""
        if self.on_nonfinite == "skip":
            limit = f" after {self._consecutive_skips} consecutive skipped {self.UPDATE}s"
            self._consecutive_skips = 0
        self.last_outcome = None
        raise NonFiniteError(f"{type(self).__name__}: {what} reached {self.UPDATE} {count + 1}{limit}; {restored}")

    @eager
    def _stepped(self) -> None:
        """After an update taken: the policy's counter resets and the buffers are saved anew."""
        self._consecutive_skips = 0
        self.last_outcome = StepOutcome.STEPPED
        self._save_buffers()

    # --- state_dict ----------------------------------------------------------------------
    #
    # Laid out as torch.optim's ({"state": {param: {...}}, "param_groups": [...]}), so tools that
    # re-key or reshard optimizer state by parameter (torch.distributed.checkpoint's
    # get/set_optimizer_state_dict, FSDP) carry the wrapper's state with the inner optimizer's:
    # per-parameter tensors (meta weights, θ⁰, accumulated gradients, the meta optimizer's state)
    # sit in each parameter's entry under "reptile_opt." keys, the meta optimizer's group options
    # in each group under "reptile_opt.meta_group", and everything else (kind, version, counters)
    # in the first group under "reptile_opt".

    @eager
    def state_dict(self) -> dict[str, Any]:
        for pre_hook in self._optimizer_state_dict_pre_hooks.values():
            pre_hook(self)
        self._adopt_new_groups()
        self._materialize()
        own = self._state()
        inner = self.inner.state_dict()
        keys = [k for g in inner["param_groups"] for k in g["params"]]
        state = {k: dict(v) for k, v in inner["state"].items()}
        groups = [dict(g) for g in inner["param_groups"]]
        for key, extra in zip(keys, own.per_param, strict=False):
            if extra:
                state.setdefault(key, {}).update({PREFIX + name: value for name, value in extra.items()})
        if own.meta is not None:
            meta_keys = [k for g in own.meta["param_groups"] for k in g["params"]]
            for key, meta_key in zip(keys, meta_keys, strict=True):
                for name, value in own.meta["state"].get(meta_key, {}).items():
                    state.setdefault(key, {})[f"{PREFIX}meta.{name}"] = value
            for group, meta_group in zip(groups, own.meta["param_groups"], strict=True):
                group[META_GROUP] = {k: v for k, v in meta_group.items() if k != "params"}
        saved_buffers = self._saved_buffers if self.module is not None else None
        groups[0][HEADER] = {
            "kind": type(self).__name__,
            "version": STATE_VERSION,
            "inner_type": type(self.inner).__qualname__,
            "param_shapes": [[list(p.shape) for p in g["params"]] for g in self.inner.param_groups],
            "skipped_steps": self.skipped_steps,
            "consecutive_skips": self._consecutive_skips,
            "buffers": None if saved_buffers is None else [b.clone() for b in saved_buffers],
            "inner_fresh": self._inner_fresh,
            "stale_state": list(self._stale_state),
            **own.header,
        }
        state_dict: dict[str, Any] = {"state": state, "param_groups": groups}
        for post_hook in self._optimizer_state_dict_post_hooks.values():
            result = post_hook(self, state_dict)
            if result is not None:
                state_dict = result
        return state_dict

    @eager
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        owner = type(self).__name__
        if not isinstance(state_dict, dict):
            raise TypeError(f"Invalid {owner} state_dict: expected a dict, got {type(state_dict).__name__}")
        state_dict = dict(state_dict)
        for pre_hook in self._optimizer_load_state_dict_pre_hooks.values():
            result = pre_hook(self, state_dict)
            if result is not None:
                state_dict = result
        self._adopt_new_groups()
        inner, own = self._split(state_dict)
        self._check_common(own, inner)
        self._check_state(own)  # everything is checked before anything changes
        self.inner.load_state_dict(inner)
        self.skipped_steps = int(own.header["skipped_steps"])
        self._consecutive_skips = int(own.header["consecutive_skips"])
        self._inner_fresh = own.header["inner_fresh"]
        self._stale_state = list(own.header["stale_state"])
        if own.header["buffers"] is not None and self.module is not None:
            self._saved_buffers = [b.clone() for b in own.header["buffers"]]
        else:  # saved without a module: the buffers as they are now are the best start there is
            self._saved_buffers = None
            self._save_buffers()
        self._load_state(own)
        self.last_outcome = None
        # torch.optim's load_state_dict gives the inner optimizer new group dicts and a new state
        # dict; share those, so schedulers and tools acting on this optimizer still reach them.
        self.param_groups = self.inner.param_groups
        self.state = self.inner.state
        for post_hook in self._optimizer_load_state_dict_post_hooks.values():
            post_hook(self)

    def _split(self, state_dict: dict[str, Any]) -> tuple[dict[str, Any], WrapperState]:
        """A state_dict() (its parameters keyed by index, or by name as DCP keys them) taken
        apart into the inner optimizer's state_dict and the wrapper's own state."""
        owner = type(self).__name__
        state, groups = state_dict.get("state"), state_dict.get("param_groups")
        if not isinstance(state, dict) or not isinstance(groups, list) or not groups or not all(
                isinstance(g, dict) and isinstance(g.get("params"), list) for g in groups):
            raise ValueError(f"Invalid {owner} state_dict: not an optimizer state_dict (no 'state' and "
                             "'param_groups')")
        header = groups[0].get(HEADER)
        check_header(header, owner, ("inner_type", "param_shapes", "skipped_steps", "consecutive_skips",
                                     "buffers", "inner_fresh", "stale_state", *self.STATE_KEYS))
        keys = [k for g in groups for k in g["params"]]
        inner_state = {}
        for key, entry in state.items():
            if not isinstance(entry, dict):
                raise ValueError(f"Invalid {owner} state_dict: state[{key!r}] is not a dict")
            kept = {name: value for name, value in entry.items() if not str(name).startswith(PREFIX)}
            if kept:
                inner_state[key] = kept
        inner = {"state": inner_state,
                 "param_groups": [{k: v for k, v in g.items() if not str(k).startswith(HEADER)} for g in groups]}
        per_param = [{name[len(PREFIX):]: value for name, value in state.get(key, {}).items()
                      if str(name).startswith(PREFIX) and not str(name).startswith(META_PREFIX)} for key in keys]
        meta = None
        if all(META_GROUP in g for g in groups):
            meta_groups, start = [], 0
            for g in groups:
                meta_groups.append({**g[META_GROUP], "params": list(range(start, start + len(g["params"])))})
                start += len(g["params"])
            meta_state = {}
            for index, key in enumerate(keys):
                entry = {name[len(META_PREFIX):]: value for name, value in state.get(key, {}).items()
                         if str(name).startswith(META_PREFIX)}
                if entry:
                    meta_state[index] = entry
            meta = {"state": meta_state, "param_groups": meta_groups}
        return inner, WrapperState(dict(header), per_param, meta)

    def _check_common(self, own: WrapperState, inner: dict[str, Any]) -> None:
        owner = type(self).__name__
        header = own.header
        if header["inner_type"] != type(self.inner).__qualname__:
            raise ValueError(f"Invalid {owner} state_dict: inner_type {header['inner_type']} state, but the "
                             f"inner optimizer here is {type(self.inner).__qualname__}")
        shapes = [[list(p.shape) for p in g["params"]] for g in self.inner.param_groups]
        if header["param_shapes"] != shapes:
            raise ValueError(f"Invalid {owner} state_dict: param_shapes {_shapes(header['param_shapes'])} "
                             f"do not match this optimizer's {_shapes(shapes)}")
        check_saved_optimizer(inner, self.inner, "param_groups", owner)
        for key in ("skipped_steps", "consecutive_skips"):
            check_saved_count(header, key, owner)
        self._check_flag(header, "inner_fresh")
        stale, count = header["stale_state"], sum(len(g["params"]) for g in self.inner.param_groups)
        if not isinstance(stale, list) or not all(isinstance(i, int) and 0 <= i < count for i in stale):
            raise ValueError(f"Invalid {owner} state_dict: stale_state {stale!r} is not a list of parameter indices")
        buffers = header["buffers"]
        if buffers is not None and self.module is not None:
            live = self._buffers()
            if not isinstance(buffers, list) or len(buffers) != len(live) or not all(
                    isinstance(s, Tensor) and s.shape == b.shape for s, b in zip(buffers, live, strict=True)):
                raise ValueError(f"Invalid {owner} state_dict: buffers do not match the module's buffers")

    def _check_flag(self, header: dict[str, Any], key: str, *, optional: bool = False) -> None:
        """``header[key]`` is a bool (or None, where ``optional``), else a ValueError naming it."""
        value = header[key]
        if not isinstance(value, bool) and not (optional and value is None):
            raise ValueError(f"Invalid {type(self).__name__} state_dict: {key} {value!r} is not a bool")

    def _check_equal(self, header: dict[str, Any], key: str, live: int) -> None:
        """A saved hyperparameter that fixes the trajectory must be the live one."""
        saved = check_saved_count(header, key, type(self).__name__, minimum=1)
        if saved != live:
            raise ValueError(f"Invalid {type(self).__name__} state_dict: {key} {saved}, but this optimizer's "
                             f"is {live}")

    def _check_meta(self, own: WrapperState, meta_optimizer: Optimizer) -> dict[str, Any]:
        """The saved meta optimizer state, of the live meta optimizer's type."""
        owner = type(self).__name__
        saved_type = own.header["meta_optimizer_type"]
        if saved_type != type(meta_optimizer).__qualname__:
            raise ValueError(f"Invalid {owner} state_dict: meta_optimizer_type {saved_type} state, but the meta "
                             f"optimizer here is {type(meta_optimizer).__qualname__}")
        if own.meta is None:
            raise ValueError(f"Invalid {owner} state_dict: its param groups hold no {META_GROUP}")
        check_saved_optimizer(own.meta, meta_optimizer, "meta_optimizer", owner)
        return own.meta

    def _state(self) -> WrapperState:
        raise NotImplementedError

    def _check_state(self, own: WrapperState) -> None:
        """Refuse (ValueError naming the field) what ``_load_state`` could not load; change nothing."""

    def _load_state(self, own: WrapperState) -> None:
        raise NotImplementedError

    def __getstate__(self) -> dict[str, Any]:
        # All of it, not only Optimizer's three keys: the inner optimizer, meta weights and
        # counters are this optimizer's state. Pickling keeps param_groups shared with inner's.
        return dict(self.__dict__)

    def __setstate__(self, state: dict[str, Any]) -> None:
        install_compile_support(type(self))  # unpickled in a process that built none yet
        super().__setstate__(state)  # restores hook dicts and re-patches step, as torch.optim does


def _shapes(groups: Sequence[Any]) -> str:
    text = repr(groups)
    return text if len(text) <= 120 else text[:117] + "..."
