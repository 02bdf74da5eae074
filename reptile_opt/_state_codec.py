"""The wrappers' state_dict layout, laid out as torch.optim's, and the placeholders that keep its
keys constant. Reading a state never changes the optimizer it is read from.

A wrapper's state_dict is its inner optimizer's state_dict with the wrapper's own entries beside
the inner ones, under the wrapper's ``KEY`` (``"reptile"``, ``"accumulation"``, ``"fomaml"``), so
wrappers nest without collision and tools that re-key or reshard optimizer state by parameter
(torch.distributed.checkpoint, FSDP) carry them:

* per parameter, in ``state[param]``: ``KEY.<name>`` (the meta weight, θ⁰, the accumulated
  gradient, the module's buffers on the first parameter) and ``KEY.meta.<name>`` (the meta
  optimizer's state);
* per group, in every group: ``KEY`` (a dict of plain values: kind, version, counters, the
  construction settings that fix the trajectory) and ``KEY.meta_group`` (the meta optimizer's
  group options). No tensors sit in the param groups;
* the inner state_dict's other top-level keys (an RNG state, say) as they are.

**Placeholders.** torch.distributed.checkpoint loads only the keys its template has (a fresh
optimizer's state_dict) and skips the others without a word. So where an optimizer holds no
state for a parameter yet (before its first step, after ``reset_inner_state``), the state_dict
shows the state its first step would create, computed on a scratch copy of the optimizer over
copies of the parameters, at lr 0, with the RNG forked: the optimizer itself, its parameters,
counters and RNG are never touched. The header lists the placeholders, and loading drops them.
"""

from __future__ import annotations

import copy
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

__all__ = ["STATE_VERSION", "Placeholders", "WrapperState", "check_header", "check_saved_count",
           "check_saved_optimizer", "join_header", "placeholders", "split_header", "without_placeholders"]

# The version of every wrapper's state_dict layout; load_state_dict reads this one only.
STATE_VERSION = 2
_OLD_HEADER = "reptile_opt"  # version 1 kept its header in the first group under this key


@dataclass
class WrapperState:
    """A wrapper's own state, beside its inner optimizer's."""

    header: dict[str, Any]  # plain values only: counters, settings, types
    per_param: list[dict[str, Any]]  # tensors kept per parameter, in the inner optimizer's order
    meta: dict[str, Any] | None = None  # the meta optimizer's state_dict, if the wrapper has one
    buffers: list[Any] | None = None  # the module's buffers as the current update began (loading only)


@dataclass
class Placeholders:
    """Stand-in state for the parameters an optimizer holds none for yet (see the module doc)."""

    state: dict[int, dict[str, Any]] = field(default_factory=dict)  # by parameter index
    group_keys: list[dict[str, Any]] = field(default_factory=list)  # what the first step adds to each group

    def header(self) -> dict[str, Any]:
        return {"params": sorted(self.state), "group_keys": [sorted(keys) for keys in self.group_keys]}


# Header entries that are lists over the param groups, lists of parameter indices, and
# placeholder listings ({"params": indices, "group_keys": per group}): each group's header holds
# its own part, so a group's entry does not depend on the other groups (a repeated or reordered
# group has the same representation, as timm's and torch's state-dict tests ask).
_PER_GROUP = ("param_shapes", "counter_keys")
_INDICES = ("no_grad",)
_LISTINGS = ("placeholders", "meta_placeholders")


def split_header(header: dict[str, Any], sizes: Sequence[int]) -> list[dict[str, Any]]:
    """One header per param group (of ``sizes`` parameters each), its lists cut to the group."""
    starts = [sum(sizes[:g]) for g in range(len(sizes))]

    def local(indices: list[int], g: int) -> list[int]:
        return [i - starts[g] for i in indices if starts[g] <= i < starts[g] + sizes[g]]

    parts = []
    for g in range(len(sizes)):
        part = dict(header)
        for key in _PER_GROUP:
            if key in header:
                part[key] = header[key][g]
        for key in _INDICES:
            if key in header:
                part[key] = local(header[key], g)
        for key in _LISTINGS:
            if key in header:
                listing = header[key]
                part[key] = {"params": local(listing["params"], g),
                             "group_keys": listing["group_keys"][g] if listing["group_keys"] else []}
        parts.append(part)
    return parts


def join_header(parts: Sequence[dict[str, Any]], sizes: Sequence[int], owner: str) -> dict[str, Any]:
    """The one header ``split_header`` cut into ``parts``; a ValueError where the groups'
    shared entries differ."""
    own = (*_PER_GROUP, *_INDICES, *_LISTINGS)
    shared = {k: v for k, v in parts[0].items() if k not in own}
    for index, part in enumerate(parts):
        if {k: v for k, v in part.items() if k not in own} != shared:
            raise ValueError(f"Invalid {owner} state_dict: param group {index}'s header differs from the first group's")
    starts = [sum(sizes[:g]) for g in range(len(sizes))]
    header = dict(shared)

    def indices(value: object, g: int) -> list[int]:
        if not isinstance(value, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in value):
            raise ValueError(f"Invalid {owner} state_dict: param group {g}'s {value!r} is not a list of indices")
        return [starts[g] + i for i in value]

    for key in _PER_GROUP:
        if key in parts[0]:
            header[key] = [part.get(key) for part in parts]
    for key in _INDICES:
        if key in parts[0]:
            header[key] = [i for g, part in enumerate(parts) for i in indices(part.get(key), g)]
    for key in _LISTINGS:
        if key in parts[0]:
            listings: list[Any] = [part.get(key) for part in parts]
            if not all(isinstance(x, dict) and "params" in x and "group_keys" in x for x in listings):
                raise ValueError(f"Invalid {owner} state_dict: {key} {listings!r} are not placeholder listings")
            header[key] = {"params": [i for g, x in enumerate(listings) for i in indices(x["params"], g)],
                           "group_keys": [x["group_keys"] for x in listings]}
    return header


def check_saved_count(state_dict: dict[str, Any], key: str, owner: str, minimum: int = 0) -> int:
    """``state_dict[key]``, an int ≥ ``minimum`` (bools refused), or a ValueError naming it."""
    value = state_dict[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"Invalid {owner} state_dict: {key} {value!r} is not an int ≥ {minimum}")
    return int(value)


def check_header(header: object, owner: str, keys: Sequence[str]) -> None:
    """A wrapper's header of ``owner``'s kind and this version, holding ``keys``; else one line."""
    if not isinstance(header, dict):
        raise ValueError(f"Invalid {owner} state_dict: not a {owner} state_dict (no header)")
    kind = header.get("kind")
    if kind != owner:
        what = f"a {kind}'s" if isinstance(kind, str) else "not a reptile_opt state_dict (no 'kind')"
        raise ValueError(f"Invalid {owner} state_dict: kind: it is {what}")
    version = header.get("version")
    if version != STATE_VERSION:
        raise ValueError(f"Invalid {owner} state_dict: version {version!r}; this reptile_opt reads "
                         f"version {STATE_VERSION}")
    missing = [k for k in keys if k not in header]
    if missing:
        raise ValueError(f"Invalid {owner} state_dict: missing keys {missing}")


def check_old_layout(groups: list[dict[str, Any]], owner: str) -> None:
    """Refuse, in one line, a state_dict of reptile_opt's first layout (nothing converts it)."""
    if groups and isinstance(groups[0].get(_OLD_HEADER), dict):
        version = groups[0][_OLD_HEADER].get("version")
        raise ValueError(f"Invalid {owner} state_dict: version {version!r} (an older reptile_opt's layout); "
                         f"this reptile_opt reads version {STATE_VERSION}")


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


def _params(optimizer: Optimizer) -> list[Tensor]:
    return [p for group in optimizer.param_groups for p in group["params"]]


def _cuda_devices(params: Sequence[Tensor]) -> list[int]:
    return sorted({p.device.index or 0 for p in params if p.device.type == "cuda"})


def placeholders(optimizer: Optimizer, needed: Sequence[int] | None = None) -> Placeholders:
    """The state ``optimizer``'s next step would create for the parameters it holds none for
    (those in ``needed``, by index, or all such), computed on a scratch copy (see the module doc).

    Empty for an optimizer whose step needs a closure (LBFGS) or whose step makes no state (SGD
    without momentum)."""
    params = _params(optimizer)
    if needed is None:
        needed = [i for i, p in enumerate(params) if not optimizer.state.get(p)]
    if not needed:
        return Placeholders()
    memo: dict[int, Any] = {}
    for p in params:  # the parameters' attributes too (Adahessian keeps p.hess)
        clone = p.detach().clone().requires_grad_(p.requires_grad)
        clone.__dict__.update(copy.deepcopy(p.__dict__))
        memo[id(p)] = clone
    # the copy's state without the empty entries the wrapper keeps (Adagrad's __setstate__
    # reads a "step" from every entry)
    memo[id(optimizer.state)] = defaultdict(dict, {memo[id(p)]: copy.deepcopy(entry, memo)
                                                   for p, entry in optimizer.state.items() if entry and id(p) in memo})
    with torch.random.fork_rng(devices=_cuda_devices(params)):
        try:
            scratch = copy.deepcopy(optimizer, memo)
        except (TypeError, RuntimeError, AttributeError, KeyError):  # a copy it does not allow
            return Placeholders()
        clones = _params(scratch)
        for index, clone in enumerate(clones):
            clone.grad = torch.zeros_like(clone) if clone.requires_grad else None
            if index in needed:
                scratch.state.pop(clone, None)
        before = [set(group) for group in scratch.param_groups]
        for group in scratch.param_groups:
            if "lr" in group and group["lr"] is not None:
                group["lr"] = torch.zeros_like(group["lr"]) if isinstance(group["lr"], Tensor) else 0.0
        try:
            step = type(scratch).step
            getattr(step, "__wrapped__", step)(scratch)  # torch's step wrapper runs the hooks: not for this
        except (TypeError, RuntimeError, AttributeError, KeyError):  # a step that needs a closure (or
            return Placeholders()  # its own setup) on a scratch copy: no structure to give
    state = {i: dict(scratch.state[clones[i]]) for i in needed if scratch.state.get(clones[i])}
    group_keys = [{k: v for k, v in group.items() if k not in keys}
                  for group, keys in zip(scratch.param_groups, before, strict=True)]
    if not any(group_keys) and not state:
        return Placeholders()
    return Placeholders(state, group_keys)


def without_placeholders(saved: dict[str, Any], listed: object, owner: str, what: str) -> dict[str, Any]:
    """An optimizer state_dict with the placeholders its header lists taken out again."""
    if not isinstance(listed, dict) or not isinstance(listed.get("params"), list) or \
            not isinstance(listed.get("group_keys"), list):
        raise ValueError(f"Invalid {owner} state_dict: {what} placeholders {listed!r} are not a dict of lists")
    groups = saved["param_groups"]
    keys = [k for g in groups for k in g["params"]]
    indices = set(listed["params"])
    if not all(isinstance(i, int) and 0 <= i < len(keys) for i in indices) or \
            len(listed["group_keys"]) not in (0, len(groups)):
        raise ValueError(f"Invalid {owner} state_dict: {what} placeholders {listed!r} do not match its parameters")
    state: dict[Any, Any] = {k: {} if index in indices else saved["state"].get(k, {}) for index, k in enumerate(keys)}
    group_keys = listed["group_keys"] or [[] for _ in groups]
    groups = [{k: v for k, v in g.items() if k not in set(drop)} for g, drop in zip(groups, group_keys, strict=True)]
    return {**saved, "state": state, "param_groups": groups}


def with_placeholders(saved: dict[str, Any], found: Placeholders) -> dict[str, Any]:
    """An optimizer state_dict with ``found``'s placeholders filled in (its own dicts copied)."""
    if not found.state and not any(found.group_keys):
        return saved
    keys = [k for g in saved["param_groups"] for k in g["params"]]
    state = dict(saved["state"])
    for index, entry in found.state.items():
        state[keys[index]] = entry
    groups = [{**extra, **g} for g, extra in zip(saved["param_groups"], found.group_keys, strict=True)]
    return {**saved, "state": state, "param_groups": groups}


def entries(state: dict[Any, dict[str, Any]], key: Any, prefix: str) -> Iterator[tuple[str, Any]]:
    """The ``prefix``-ed entries of ``state[key]``, with the prefix taken off."""
    for name, value in state.get(key, {}).items():
        if isinstance(name, str) and name.startswith(prefix):
            yield name[len(prefix):], value
