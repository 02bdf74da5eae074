"""Small problems shared by the tests: a quadratic over a list of parameters, a tiny MLP and its batches."""

from __future__ import annotations

import torch

from reptile_opt.testing.strategies import make_inner_optimizer


def quadratic_loss(params, targets):
    return sum(((p - t) ** 2).sum() * (i + 1) for i, (p, t) in enumerate(zip(params, targets, strict=True)))


def clone_params(params):
    return [torch.nn.Parameter(p.detach().clone()) for p in params]


def targets_for(params, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(p.shape, generator=g, dtype=torch.float64).to(p.dtype) for p in params]


def inner_step(opt, params, targets):
    opt.zero_grad()
    quadratic_loss(params, targets).backward()
    opt.step()


def run_plain(params, targets, name, lr, steps):
    """θᴸ: the inner optimizer alone for ``steps`` steps from a copy of ``params``."""
    params = clone_params(params)
    opt = make_inner_optimizer(name, params, lr)
    for _ in range(steps):
        inner_step(opt, params, targets)
    return [p.detach() for p in params], opt


def small_model(seed=0):
    """A 3 → 4 → 1 tanh MLP, initialised from ``seed``."""
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 1))


def batch(seed):
    """Five (x, y) regression samples for ``small_model``, drawn from ``seed``."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(5, 3, generator=g), torch.randn(5, 1, generator=g)


WRAPPER_KEYS = ("reptile", "accumulation", "fomaml")  # each wrapper's state_dict prefix


def wrapper_header(state_dict: dict, key: str | None = None) -> dict:
    """A wrapper's own entries in its state_dict: the first param group's ``KEY`` dict (every
    group holds the same; docs: the wrapper contract). ``key`` None: the outermost wrapper's."""
    group = state_dict["param_groups"][0]
    if key is None:
        key = next(k for k in WRAPPER_KEYS if isinstance(group.get(k), dict))
    return group[key]


def edit_wrapper_header(state_dict: dict, drop: str | None = None, **changes) -> None:
    """Change the wrapper's header in every param group, in place (or drop one of its keys)."""
    key = next(k for k in WRAPPER_KEYS if isinstance(state_dict["param_groups"][0].get(k), dict))
    for group in state_dict["param_groups"]:
        group[key] = {**group[key], **changes}
        if drop is not None:
            del group[key][drop]


def session_settings() -> None:
    """The suite's hypothesis profiles (``HYPOTHESIS_PROFILE``'s loaded, ``ci`` by default) and
    torch.backends flags settable, as a test process starts, and again after importing
    ``torch.testing._internal``, which loads a hypothesis profile of its own (re-registering
    ``dev``) and forbids setting torch.backends flags outside a context manager."""
    import os

    import torch
    from hypothesis import HealthCheck, settings

    settings.register_profile("ci", deadline=None, max_examples=25, suppress_health_check=[HealthCheck.too_slow])
    settings.register_profile("dev", deadline=None, max_examples=200)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
    torch.backends.flags_frozen.__globals__["__allow_nonbracketed_mutation_flag"] = True  # what it reads


def assert_same(a, b, where="state_dict"):
    """Equal containers, tensors equal bit for bit (NaN where NaN), other values ==."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} vs {list(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), f"{where}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert (a.dtype, a.shape) == (b.dtype, b.shape), f"{where}: {a.dtype}, {a.shape} vs {b.dtype}, {b.shape}"
        assert bool(((a == b) | (a.isnan() & b.isnan())).all()), f"{where}: {a} vs {b}"
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"
