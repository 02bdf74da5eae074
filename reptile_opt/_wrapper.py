"""The contract every optimizer wrapper of reptile_opt keeps (docs/reptile_optimizer.md, "The
wrapper contract"): shared param groups and state, adopted new groups, one non-finite policy whose
outcome the caller can read, buffers put back on a skip, and a versioned state dict (laid out in
``_state_codec``) that reading never changes and loading checks in full before anything changes.

``MetaWrapper`` adds what the two meta-learning wrappers share: the meta optimizer, the counters
of inner steps and meta steps, and ``reset_inner_state``.
"""

from __future__ import annotations

import copy
import enum
import math
import sys
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from ._checks import check_bool, check_choice, check_count
from ._compile import eager, install_compile_support
from ._state_codec import (
    STATE_VERSION,
    Placeholders,
    WrapperState,
    check_header,
    check_old_layout,
    check_saved_count,
    check_saved_optimizer,
    entries,
    join_header,
    placeholders,
    split_header,
    with_placeholders,
    without_placeholders,
)
from ._tensors import copy_, local_tensors, poisoned_state
from .distributed import any_rank
from .errors import NonFiniteError
from .functional import all_finite
from .lerp_sgd import LerpSGD

__all__ = ["MetaWrapper", "StepOutcome", "WrappedOptimizer", "check_inner", "wrapped_chain"]

NONFINITE_POLICIES = ("raise", "skip")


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


def _is_zero(optimizer: Optimizer) -> bool:
    """ZeroRedundancyOptimizer keeps each rank's state apart and consolidates it itself: its state
    is left as it is (no entries added, no placeholders)."""
    module = sys.modules.get("torch.distributed.optim.zero_redundancy_optimizer")
    return module is not None and isinstance(optimizer, module.ZeroRedundancyOptimizer)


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
    * **State**: ``state_dict()`` only reads; it is laid out as torch.optim's (``_state_codec``)
      and carries ``"kind"`` and ``"version"``; ``load_state_dict`` refuses another kind,
      another version, other construction settings that fix the trajectory and another
      parameter layout, in one line naming the field, before anything changes.
    * The inner optimizer holds a state entry (maybe empty) for every parameter, so tools that
      step an optimizer that shows no state (torch.distributed.checkpoint's
      ``_init_optim_state``) never step a wrapper.

    Subclasses set ``KEY`` (their state_dict prefix), implement ``step``, ``_state()`` (a
    ``WrapperState``), ``_check_state(own)`` and ``_load_state(own)``, call ``_begin_update()``
    when an update (window, meta-iteration) begins, ``_inner_step(closure)`` for the inner
    optimizer's step and ``_stepped()`` / ``_skip_or_raise(...)`` after their update, and,
    where they keep something per param group, implement ``_adopt_group(index, group)``.
    """

    KEY: ClassVar[str]  # the prefix of the wrapper's own entries in its state_dict
    STATE_KEYS: ClassVar[tuple[str, ...]] = ()  # the subclass's own keys in the state_dict's header
    UPDATE: ClassVar[str] = "step"  # what the wrapper's update is called in messages
    NESTING_HINT: ClassVar[str] = ""  # what to do instead of wrapping a wrapper of the same class
    is_second_order: ClassVar[bool] = False  # timm's train loop asks (create_graph in backward)
    inner: Optimizer

    def __init__(self, inner: Optimizer, *, on_nonfinite: str = "raise", check_finite: bool = True,
                 max_consecutive_skips: int = 10, module: nn.Module | None = None) -> None:
        check_inner(inner)
        if any(isinstance(o, type(self)) for o in wrapped_chain(inner)):
            raise TypeError(f"Invalid inner optimizer: a {type(self).__name__} cannot be nested in another"
                            f"{'; ' + self.NESTING_HINT if self.NESTING_HINT else ''}")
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
        self._saved_buffers: list[Tensor] | None = None  # the buffers as the current update began
        self._losses_finite: Tensor | bool = True  # AND over the current update's losses (on device)
        self._adopted_groups = len(inner.param_groups)
        self._counter_keys: list[list[str]] = [[] for _ in inner.param_groups]  # group keys the inner step adds
        self._stateless = False  # the inner step makes no state (no placeholders to look for)
        # The state the inner optimizer's constructor made (Adagrad's sums, Adahessian's hessian
        # step), which its step expects: what a fresh inner optimizer starts from.
        self._fresh_state = {p: _copied(entry) for p, entry in inner.state.items() if entry}
        super().__init__(inner.param_groups, inner.defaults)
        self.param_groups = inner.param_groups
        self.state = inner.state
        self._fill_state()
        self._save_buffers()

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
        if len(groups) == self._adopted_groups:
            return
        if len(groups) < self._adopted_groups:
            raise RuntimeError(f"{type(self).__name__}: the inner optimizer has {len(groups)} param groups, "
                               f"but {self._adopted_groups} were adopted; param groups cannot be removed")
        while self._adopted_groups < len(groups):
            group = groups[self._adopted_groups]
            self._adopt_group(self._adopted_groups, group)
            # a group listed again (timm's and torch's repeated-group tests) keeps its counter keys
            known = zip(groups[:len(self._counter_keys)], self._counter_keys, strict=True)
            self._counter_keys.append(next((list(keys) for g, keys in known if g is group), []))
            self._adopted_groups += 1
        self._stateless = False
        self._fill_state()

    def _adopt_group(self, index: int, group: dict[str, Any]) -> None:
        """Keep what the wrapper keeps per group for a new one (nothing, by default)."""

    def _params(self) -> list[Tensor]:
        groups = self.inner.param_groups
        return list(groups[0]["params"]) if len(groups) == 1 else [p for g in groups for p in g["params"]]

    # --- the inner optimizer -----------------------------------------------------------------

    @eager
    def _fill_state(self) -> None:
        """An entry for every parameter in the inner state, empty until its optimizer fills it."""
        if not _is_zero(self.inner):
            state = self.inner.state
            for p in self._params():
                if p not in state:
                    state[p] = {}

    def _inner_step(self, closure: Any = None) -> float | None:
        """The inner optimizer's step, noting the keys it adds to its param groups (LAMB's and
        Adan's ``step``): a fresh inner optimizer has none of them."""
        groups = self.inner.param_groups
        sizes = [len(g) for g in groups]
        loss: float | None = self.inner.step(closure)
        for i, (group, size) in enumerate(zip(groups, sizes, strict=True)):
            if len(group) != size:
                self._note_counter_keys(i, list(group)[size:])
        return loss

    @eager
    def _note_counter_keys(self, index: int, keys: list[str]) -> None:
        self._counter_keys[index] += [k for k in keys if k not in self._counter_keys[index]]

    @eager
    def _reset_inner(self) -> None:
        """A fresh inner optimizer: its per-parameter state and the counters its step keeps in
        the param groups dropped (the hyperparameters, lr included, stay)."""
        self.inner.state.clear()
        for param, entry in self._fresh_state.items():
            self.inner.state[param] = _copied(entry, param.device)
        for group, keys in zip(self.inner.param_groups, self._counter_keys, strict=True):
            for key in keys:
                group.pop(key, None)
        self._fill_state()

    @eager
    def _drop_poisoned_inner_state(self) -> None:
        """Inner state holding NaN/inf is dropped: those parameters start the inner optimizer afresh."""
        params = self._params()
        for index in poisoned_state(self.inner, params):
            param = params[index]
            self.inner.state[param] = _copied(self._fresh_state.get(param, {}), param.device)

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.inner.zero_grad(set_to_none=set_to_none)

    # --- torch.amp.GradScaler ----------------------------------------------------------------

    def _scaler_skipped(self) -> bool:
        """Under ``scaler.step(opt)`` (a subclass with ``_step_supports_amp_scaling``, which the
        scaler calls at every step with ``grad_scale`` and ``found_inf`` set instead of calling
        only the steps it keeps): whether the scaler found an inf/NaN, so that the step is not
        taken (``last_outcome`` ``SKIPPED``, not counted in ``skipped_steps``); else the
        gradients are unscaled here, as the scaler would have (one host sync, as its own)."""
        found_inf = self.__dict__.get("found_inf")
        if found_inf is None:
            return False
        if bool(found_inf):
            self.last_outcome = StepOutcome.SKIPPED
            return True
        scale = self.__dict__.get("grad_scale")  # None: the loop called scaler.unscale_(opt) itself
        if scale is not None:
            grads = list({id(p): p.grad for p in self._params() if p.grad is not None}.values())  # each once
            if grads:
                torch._foreach_mul_(local_tensors(grads), scale.double().reciprocal().float())
        return False

    # --- the non-finite policy -------------------------------------------------------------

    def _buffers(self) -> list[Tensor]:
        return [] if self.module is None else list(self.module.buffers())

    @eager
    def _begin_update(self) -> None:
        """An update (window, meta-iteration) begins: its losses are checked afresh."""
        self._losses_finite = True

    def _save_buffers(self) -> None:
        """The module's buffers as the next update begins (after the last one ended: the first
        forward pass of the next writes them before its ``step()``): what a skip puts back."""
        buffers = self._buffers()
        if not buffers:
            return
        saved = self._saved_buffers
        if saved is not None and len(saved) == len(buffers) and all(
                s.shape == b.shape and s.dtype == b.dtype and s.device == b.device
                for s, b in zip(saved, buffers, strict=True)):
            with torch.no_grad():
                copy_(saved, buffers, foreach=False)
        else:  # the first time, or after model.to(): new copies
            self._saved_buffers = [b.detach().clone() for b in buffers]

    def _note_loss(self, loss: object) -> None:
        """AND a loss's finiteness into the update's flag; a tensor's stays on its device (no sync)."""
        if not self.check_finite:
            return
        if isinstance(loss, Tensor):
            finite = loss.detach().isfinite().all()
            self._losses_finite = finite if self._losses_finite is True else self._losses_finite & finite
        elif isinstance(loss, (int, float)) and not math.isfinite(loss):
            self._losses_finite = False

    def _losses_bad(self) -> bool:
        flag = self._losses_finite
        return not (flag if isinstance(flag, bool) else bool(flag))

    def _non_finite(self, tensors: Sequence[Tensor], what: str) -> str | None:
        """What is not finite at the update (a loss, ``tensors`` as ``what``, a buffer), or None;
        every rank of a sharded model answers alike (one sync)."""
        local = local_tensors(list(tensors))
        losses_bad, tensors_bad = any_rank([self._losses_bad(), not all_finite(local)], list(tensors))
        if losses_bad:
            return "a non-finite loss"
        if tensors_bad:
            return what
        if self.module is not None and not all_finite([b for b in self._buffers() if b.is_floating_point()]):
            return "non-finite buffers"
        return None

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

    @property
    def _in_update(self) -> bool:
        """Whether an update (window, meta-iteration) has begun and not ended."""
        raise NotImplementedError

    def _inner_placeholders(self) -> Placeholders:
        if isinstance(self.inner, WrappedOptimizer) or _is_zero(self.inner) or self._stateless:
            return Placeholders()  # a wrapped inner optimizer's state_dict has its own
        found = placeholders(self.inner)
        if not found.state and not any(found.group_keys) and all(not s for s in self.inner.state.values()):
            self._stateless = True  # e.g. SGD without momentum: no scratch step next time
        return found

    @eager
    def state_dict(self) -> dict[str, Any]:
        for pre_hook in self._optimizer_state_dict_pre_hooks.values():
            pre_hook(self)
        self._adopt_new_groups()
        own = self._state()
        found = self._inner_placeholders()
        inner = with_placeholders(self.inner.state_dict(), found)
        prefix = self.KEY + "."
        keys = [k for g in inner["param_groups"] for k in g["params"]]
        state = {k: dict(v) for k, v in inner["state"].items()}
        groups = [dict(g) for g in inner["param_groups"]]
        for key, extra in zip(keys, own.per_param, strict=False):
            state.setdefault(key, {}).update({prefix + name: value for name, value in extra.items()})
        buffers = (self._saved_buffers or []) if self.module is not None else []
        for index, buffer in enumerate(buffers):  # on the first parameter: no tensors in the param groups
            state.setdefault(keys[0], {})[f"{prefix}buffer.{index}"] = buffer
        if own.meta is not None:
            meta_keys = [k for g in own.meta["param_groups"] for k in g["params"]]
            for key, meta_key in zip(keys, meta_keys, strict=True):
                for name, value in own.meta["state"].get(meta_key, {}).items():
                    state.setdefault(key, {})[f"{prefix}meta.{name}"] = value
            for group, meta_group in zip(groups, own.meta["param_groups"], strict=True):
                group[prefix + "meta_group"] = {k: v for k, v in meta_group.items() if k != "params"}
        header = {
            "kind": type(self).__name__,
            "version": STATE_VERSION,
            "inner_type": type(self.inner).__qualname__,
            "param_shapes": [[list(p.shape) for p in g["params"]] for g in self.inner.param_groups],
            "skipped_steps": self.skipped_steps,
            "consecutive_skips": self._consecutive_skips,
            "losses_finite": not self._losses_bad(),
            "buffers": len(buffers) if self.module is not None else None,
            "counter_keys": [list(k) for k in self._counter_keys],
            "placeholders": found.header(),
            **own.header,
        }
        sizes = [len(g["params"]) for g in groups]
        for group, part in zip(groups, split_header(header, sizes), strict=True):
            group[self.KEY] = part  # every group: its own part, so a repeated group keeps its header
        extras = {k: v for k, v in inner.items() if k not in ("state", "param_groups")}
        state_dict: dict[str, Any] = {**extras, "state": state, "param_groups": groups}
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
        if not isinstance(self.inner, WrappedOptimizer):
            inner = without_placeholders(inner, own.header["placeholders"], owner, "inner")
        self.inner.load_state_dict(inner)
        # torch.optim's load_state_dict gives the inner optimizer new group dicts and a new state
        # dict; share those, so schedulers and tools acting on this optimizer still reach them.
        self.param_groups = self.inner.param_groups
        self.state = self.inner.state
        self._fill_state()
        header = own.header
        self.skipped_steps = int(header["skipped_steps"])
        self._consecutive_skips = int(header["consecutive_skips"])
        self._losses_finite = bool(header["losses_finite"])
        self._counter_keys = [list(k) for k in header["counter_keys"]]
        self._stateless = False
        self._saved_buffers = None
        if own.buffers is not None and self.module is not None:
            self._saved_buffers = [b.detach().clone() for b in own.buffers]
        else:  # saved without a module: the buffers as they are now are the best start there is
            self._save_buffers()
        self._load_state(own)
        self.last_outcome = None
        for post_hook in self._optimizer_load_state_dict_post_hooks.values():
            post_hook(self)

    def _split(self, state_dict: dict[str, Any]) -> tuple[dict[str, Any], WrapperState]:
        """A state_dict() (its parameters keyed by index, or by name as DCP keys them) taken
        apart into the inner optimizer's state_dict and the wrapper's own state."""
        owner, key_name, prefix = type(self).__name__, self.KEY, self.KEY + "."
        state, groups = state_dict.get("state"), state_dict.get("param_groups")
        if not isinstance(state, dict) or not isinstance(groups, list) or not groups or not all(
                isinstance(g, dict) and isinstance(g.get("params"), list) for g in groups):
            raise ValueError(f"Invalid {owner} state_dict: not an optimizer state_dict (no 'state' and "
                             "'param_groups')")
        check_old_layout(groups, owner)
        first_header = groups[0].get(key_name)
        if first_header is None:  # another wrapper's (its header names its kind), or a plain optimizer's
            first_header = next((v for v in groups[0].values() if isinstance(v, dict) and "kind" in v), None)
        required = ("inner_type", "param_shapes", "skipped_steps", "consecutive_skips", "losses_finite", "buffers",
                    "counter_keys", "placeholders", *self.STATE_KEYS)
        check_header(first_header, owner, required)
        for index, group in enumerate(groups):
            if not isinstance(group.get(key_name), dict):
                raise ValueError(f"Invalid {owner} state_dict: param group {index} has no {key_name!r} entry")
        header = join_header([g[key_name] for g in groups], [len(g["params"]) for g in groups], owner)
        for key, entry in state.items():
            if not isinstance(entry, dict):
                raise ValueError(f"Invalid {owner} state_dict: state[{key!r}] is not a dict")
        keys = [k for g in groups for k in g["params"]]

        def own_key(name: object) -> bool:
            return isinstance(name, str) and name.startswith(prefix)

        inner_state = {k: {n: v for n, v in entry.items() if not own_key(n)} for k, entry in state.items()}
        inner_groups = [{k: v for k, v in g.items() if k != key_name and not own_key(k)} for g in groups]
        extras = {k: v for k, v in state_dict.items() if k not in ("state", "param_groups")}
        inner = {**extras, "state": inner_state, "param_groups": inner_groups}
        per_param = [{n: v for n, v in entries(state, k, prefix) if not n.startswith(("meta.", "buffer."))}
                     for k in keys]
        buffers = None
        if isinstance(header["buffers"], int) and keys:
            first = state.get(keys[0], {})
            buffers = [first.get(f"{prefix}buffer.{i}") for i in range(header["buffers"])]
        meta = None
        if all(prefix + "meta_group" in g for g in groups):
            meta_groups, start = [], 0
            for g in groups:
                meta_groups.append({**g[prefix + "meta_group"], "params": list(range(start, start + len(g["params"])))})
                start += len(g["params"])
            meta_state = {}
            for index, k in enumerate(keys):
                entry = {n[len("meta."):]: v for n, v in entries(state, k, prefix) if n.startswith("meta.")}
                meta_state[index] = entry
            meta = {"state": meta_state, "param_groups": meta_groups}
        return inner, WrapperState(dict(header), per_param, meta, buffers)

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
        self._check_flag(header, "losses_finite")
        counters = header["counter_keys"]
        if not isinstance(counters, list) or len(counters) != len(self.inner.param_groups) or not all(
                isinstance(keys, list) and all(isinstance(k, str) for k in keys) for keys in counters):
            raise ValueError(f"Invalid {owner} state_dict: counter_keys {counters!r} is not a list of key lists, "
                             "one per param group")
        if own.buffers is not None and self.module is not None:
            live = self._buffers()
            if len(own.buffers) != len(live) or not all(
                    isinstance(s, Tensor) and s.shape == b.shape for s, b in zip(own.buffers, live, strict=True)):
                raise ValueError(f"Invalid {owner} state_dict: buffers do not match the module's buffers")

    def _check_flag(self, header: dict[str, Any], key: str, *, optional: bool = False) -> None:
        """``header[key]`` is a bool (or None, where ``optional``), else a ValueError naming it."""
        value = header[key]
        if not isinstance(value, bool) and not (optional and value is None):
            raise ValueError(f"Invalid {type(self).__name__} state_dict: {key} {value!r} is not a bool")

    def _check_equal(self, header: dict[str, Any], key: str, live: object) -> None:
        """A saved construction setting that fixes the trajectory must be the live one."""
        saved = header[key]
        if isinstance(live, bool):
            self._check_flag(header, key)
        else:
            saved = check_saved_count(header, key, type(self).__name__, minimum=1)
        if saved != live:
            raise ValueError(f"Invalid {type(self).__name__} state_dict: {key} {saved}, but this optimizer's "
                             f"is {live}")

    def _state(self) -> WrapperState:
        raise NotImplementedError

    def _check_state(self, own: WrapperState) -> None:
        """Refuse (ValueError naming the field) what ``_load_state`` could not load; change nothing."""

    def _load_state(self, own: WrapperState) -> None:
        raise NotImplementedError

    # --- copies ----------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        # All of it, not only Optimizer's three keys: the inner optimizer, meta weights and
        # counters are this optimizer's state. Not what belongs to the original, as with
        # torch.optim: hooks, and the ``step`` an LR scheduler patched onto the instance (a
        # closure over the original's step).
        state = dict(self.__dict__)
        state.pop("step", None)
        for name in list(state):
            if name.endswith("_hooks") and isinstance(state[name], OrderedDict):
                state[name] = OrderedDict()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        install_compile_support(type(self))  # unpickled in a process that built none yet
        super().__setstate__(state)  # restores hook dicts and re-patches step, as torch.optim does


class MetaWrapper(WrappedOptimizer):
    """What ``ReptileOptimizer`` and ``FirstOrderMAML`` share: a meta optimizer, L inner steps
    per meta-iteration, the counters, and ``reset_inner_state`` (a fresh inner optimizer, group
    counters included, after every meta-iteration, taken or skipped)."""

    STATE_KEYS: ClassVar[tuple[str, ...]] = ("meta_optimizer_type", "inner_steps", "inner_step_count",
                                             "meta_step_count", "steps_in_iteration", "meta_placeholders")
    UPDATE = "meta step"
    meta_optimizer: Optimizer

    def __init__(self, inner: Optimizer, inner_steps: int, *, reset_inner_state: bool, on_nonfinite: str,
                 check_finite: bool, max_consecutive_skips: int, module: nn.Module | None) -> None:
        inner_steps = check_count("inner_steps", inner_steps)
        check_bool("reset_inner_state", reset_inner_state)
        super().__init__(inner, on_nonfinite=on_nonfinite, check_finite=check_finite,
                         max_consecutive_skips=max_consecutive_skips, module=module)
        self.inner_steps = inner_steps
        self.reset_inner_state = reset_inner_state
        self.inner_step_count = 0
        self.meta_step_count = 0
        self._steps_in_iteration = 0  # inner steps taken in the current meta-iteration

    @property
    def _in_update(self) -> bool:
        return self._steps_in_iteration > 0

    @eager
    def _end_iteration(self, taken: bool) -> None:
        """After the meta step (``taken``) or a skipped one: counters, and the inner reset."""
        self._steps_in_iteration = 0
        if taken:
            self.meta_step_count += 1
        if self.reset_inner_state:
            self._reset_inner()
        elif not taken:
            self._drop_poisoned_inner_state()

    def _meta_state_dict(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The meta optimizer's state_dict, with placeholders where it has no state yet."""
        found = Placeholders() if isinstance(self.meta_optimizer, LerpSGD) else placeholders(self.meta_optimizer)
        return with_placeholders(self.meta_optimizer.state_dict(), found), found.header()

    def _counters_header(self) -> dict[str, Any]:
        return {"meta_optimizer_type": type(self.meta_optimizer).__qualname__, "inner_steps": self.inner_steps,
                "inner_step_count": self.inner_step_count, "meta_step_count": self.meta_step_count,
                "steps_in_iteration": self._steps_in_iteration}

    def _check_counters(self, own: WrapperState, *, last: int) -> None:
        """The counters, and the meta optimizer's saved state of the live meta optimizer's type.
        ``last``: the largest steps_in_iteration the wrapper can be saved at."""
        owner, header = type(self).__name__, own.header
        self._check_equal(header, "inner_steps", self.inner_steps)
        counts = {key: check_saved_count(header, key, owner)
                  for key in ("inner_step_count", "meta_step_count", "steps_in_iteration")}
        if counts["steps_in_iteration"] > last:
            raise ValueError(f"Invalid {owner} state_dict: steps_in_iteration {counts['steps_in_iteration']} "
                             f"must be at most {last} (inner_steps {self.inner_steps})")
        if counts["steps_in_iteration"] > counts["inner_step_count"]:
            raise ValueError(f"Invalid {owner} state_dict: steps_in_iteration {counts['steps_in_iteration']} "
                             f"exceeds inner_step_count {counts['inner_step_count']}")
        saved_type = header["meta_optimizer_type"]
        if saved_type != type(self.meta_optimizer).__qualname__:
            raise ValueError(f"Invalid {owner} state_dict: meta_optimizer_type {saved_type} state, but the meta "
                             f"optimizer here is {type(self.meta_optimizer).__qualname__}")
        if own.meta is None:
            raise ValueError(f"Invalid {owner} state_dict: its param groups hold no {self.KEY}.meta_group")
        check_saved_optimizer(own.meta, self.meta_optimizer, "meta_optimizer", owner)

    def _load_counters(self, own: WrapperState) -> None:
        assert own.meta is not None  # _check_counters refused a state without it
        self.meta_optimizer.load_state_dict(without_placeholders(
            own.meta, own.header["meta_placeholders"], type(self).__name__, "meta"))
        header = own.header
        self.inner_step_count = int(header["inner_step_count"])
        self.meta_step_count = int(header["meta_step_count"])
        self._steps_in_iteration = int(header["steps_in_iteration"])


def _copied(entry: dict[str, Any], device: torch.device | None = None) -> dict[str, Any]:
    """A copy of one parameter's optimizer state (its tensors cloned, on ``device`` if given)."""
    return {k: (v.detach().to(device, copy=True) if device is not None else v.detach().clone())
            if isinstance(v, Tensor) else copy.deepcopy(v) for k, v in entry.items()}


def _shapes(groups: Sequence[Any]) -> str:
    text = repr(groups)
    return text if len(text) <= 120 else text[:117] + "..."
