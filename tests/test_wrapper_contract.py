"""The wrapper contract (docs/reptile_optimizer.md): every wrapper — ReptileOptimizer,
GradientAccumulation, FirstOrderMAML — adopts new param groups, skips a non-finite update by
putting back everything it touched (weights, inner state, buffers), says what its last step did,
and saves a versioned state dict that a fresh process continues from bit for bit.

The first tests are the defects of issue 28; each fails at d5fe9c3 (before the contract)."""

from __future__ import annotations

import copy
import functools
import io

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from reptile_opt import FirstOrderMAML, GradientAccumulation, NonFiniteError, ReptileOptimizer, StepOutcome

from .helpers import edit_wrapper_header, wrapper_header

KINDS = ("reptile", "accumulation", "fomaml")


def bn_model(seed: int = 0) -> torch.nn.Module:
    """A 3 → 4 MLP with BatchNorm (buffers a NaN batch's forward pass poisons), its weights drawn from
    ``seed``'s own generator, not torch's global RNG."""
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Tanh(), torch.nn.Linear(4, 1))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    return model


def wrap(kind: str, model: torch.nn.Module, inner: str = "sgd", **kwargs) -> torch.optim.Optimizer:
    make = {"sgd": functools.partial(torch.optim.SGD, lr=0.1, momentum=0.9),
            "adamw": functools.partial(torch.optim.AdamW, lr=0.01)}[inner]
    opt = make(model.parameters())
    if kind == "reptile":
        return ReptileOptimizer(opt, 2, 0.5, **kwargs)
    if kind == "accumulation":
        return GradientAccumulation(opt, 2, **kwargs)
    return FirstOrderMAML(opt, 2, meta_optimizer=functools.partial(torch.optim.SGD, lr=0.05), **kwargs)


def batch(step: int, seed: int = 0, poisoned: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed * 1000 + step)
    x, y = torch.randn(6, 3, generator=g), torch.randn(6, 1, generator=g)
    if poisoned:
        x[0, 0] = float("nan")
    return x, y


def train(model, opt, steps: range, seed: int = 0, poison: frozenset[int] = frozenset()) -> list:
    outcomes = []
    for step in steps:
        x, y = batch(step, seed, step in poison)
        opt.zero_grad()
        torch.nn.functional.mse_loss(model(x), y).backward()
        opt.step()
        outcomes.append(opt.last_outcome)
    return outcomes


def state(model) -> list[torch.Tensor]:
    return [t.detach().clone() for t in (*model.parameters(), *model.buffers())]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ---- the defects ------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
def test_a_skip_puts_back_weights_and_buffers_and_training_goes_on(kind):
    """A NaN batch in the second update: the update is skipped, BatchNorm's running statistics
    are back where the update began, and the next updates learn again (finite, moving)."""
    model = bn_model()
    opt = wrap(kind, model, on_nonfinite="skip", module=model)
    per_update = 3 if kind == "fomaml" else 2
    train(model, opt, range(per_update))
    before = state(model)
    outcomes = train(model, opt, range(per_update, 2 * per_update), poison=frozenset({per_update}))
    assert outcomes[-1] is StepOutcome.SKIPPED and opt.skipped_steps == 1
    assert same(state(model), before)  # weights and buffers, bit for bit
    outcomes = train(model, opt, range(2 * per_update, 4 * per_update))
    assert outcomes.count(StepOutcome.STEPPED) == 2
    after = state(model)
    assert all(t.isfinite().all() for t in after) and not same(after, before)


def test_accumulation_skips_a_bad_window_and_starts_a_new_one():
    """Before the contract, the NaN stayed in .grad (zero_grad is a no-op mid-window) and every
    later window was non-finite: training silently stopped."""
    model = bn_model()
    opt = GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 2, on_nonfinite="skip")
    assert train(model, opt, range(4), poison=frozenset({0})) == [
        StepOutcome.ACCUMULATING, StepOutcome.SKIPPED, StepOutcome.ACCUMULATING, StepOutcome.STEPPED]
    assert all(p.grad is None or p.grad.isfinite().all() for p in model.parameters())
    assert all(p.isfinite().all() for p in model.parameters()) and opt.window_count == 1


def test_fomaml_checks_the_meta_gradient_before_stepping():
    model = bn_model()
    opt = wrap("fomaml", model)
    before = state(model)
    with pytest.raises(NonFiniteError, match="FirstOrderMAML: a non-finite meta-gradient reached meta step 1"):
        train(model, opt, range(3), poison=frozenset({0}))
    params = list(model.parameters())
    assert same(state(model)[:len(params)], before[:len(params)])  # back on θ⁰


@pytest.mark.parametrize("kind", KINDS)
def test_an_added_param_group_is_trained(kind):
    """FirstOrderMAML's meta optimizer used to keep its first groups only: an added group was
    reset to θ⁰ at every meta step and never moved."""
    model = bn_model()
    head = torch.nn.Linear(1, 1)
    opt = wrap(kind, torch.nn.Sequential(*list(model)[:-1]))
    opt.add_param_group({"params": list(model[-1].parameters()) + list(head.parameters())})
    start = [p.detach().clone() for p in (*model[-1].parameters(), *head.parameters())]
    for step in range(6):
        x, y = batch(step)
        opt.zero_grad()
        torch.nn.functional.mse_loss(head(model(x)), y).backward()
        opt.step()
    moved = [not torch.equal(p, s) for p, s in zip((*model[-1].parameters(), *head.parameters()), start, strict=True)]
    assert all(moved)


header = wrapper_header


def edited(state_dict: dict, drop: str | None = None, **changes) -> dict:
    """A deep copy of ``state_dict`` with its header changed (or one of its keys dropped)."""
    state_dict = copy.deepcopy(state_dict)
    edit_wrapper_header(state_dict, drop, **changes)
    return state_dict


@pytest.mark.parametrize("kind", KINDS)
def test_a_foreign_or_mismatched_state_dict_is_refused_in_one_line_before_anything_changes(kind):
    model = bn_model()
    opt = wrap(kind, model)
    train(model, opt, range(3))
    saved = opt.state_dict()
    fresh_model = bn_model(1)
    fresh = wrap(kind, fresh_model)
    before = copy.deepcopy(fresh.state_dict())
    other_kind = "accumulation" if kind != "accumulation" else "reptile"
    count = {"reptile": "inner_steps", "accumulation": "accumulation_steps", "fomaml": "inner_steps"}[kind]
    edits = [
        (wrap(other_kind, bn_model()).state_dict(), "kind: it is a "),
        (edited(saved, version=0), "version 0"),
        (edited(saved, **{count: 3}), f"{count} 3, but this optimizer's is 2"),
        (wrap(kind, torch.nn.Linear(3, 2)).state_dict(), "param_shapes"),
        (wrap(kind, bn_model(), inner="adamw").state_dict(), "inner_type AdamW"),
        (edited(saved, drop="skipped_steps"), "missing keys"),
        (torch.optim.SGD(model.parameters(), lr=0.1).state_dict(), "no header"),
        ({"inner": {}}, "not an optimizer state_dict"),
    ]
    for bad, message in edits:
        with pytest.raises(ValueError, match=message) as error:
            fresh.load_state_dict(bad)
        assert "\n" not in str(error.value) and str(error.value).startswith(f"Invalid {type(fresh).__name__}")
        after = fresh.state_dict()
        assert header(after)["skipped_steps"] == header(before)["skipped_steps"]
        assert repr(after["state"]) == repr(before["state"])
    fresh.load_state_dict(saved)  # its own kind loads
    fresh_model.load_state_dict(model.state_dict())  # (between iterations θ⁰ is the parameters themselves)
    assert repr(fresh.state_dict()) == repr(saved)


def test_the_state_dict_is_laid_out_as_torch_optims():
    """{"state": {param: ...}, "param_groups": [...]}: tools that re-key optimizer state by
    parameter (torch.distributed.checkpoint) carry the wrapper's state along."""
    model = bn_model()
    opt = wrap("reptile", model, inner="adamw")
    train(model, opt, range(3))
    saved = opt.state_dict()
    assert set(saved) == {"state", "param_groups"}
    entry = saved["state"][0]
    assert {"exp_avg", "exp_avg_sq", "step", "reptile.meta_weight"} <= set(entry)
    assert header(saved)["kind"] == "ReptileOptimizer" and header(saved)["version"] == 2
    assert all(group["reptile"] == header(saved) for group in saved["param_groups"])
    assert "lr" in saved["param_groups"][0]["reptile.meta_group"]
    assert not [v for g in saved["param_groups"] for v in g.values() if isinstance(v, torch.Tensor)]
    by_name = copy.deepcopy(saved)  # DCP keys parameters by name: loading maps them by position
    names = [n for n, _ in model.named_parameters()]
    by_name["state"] = {names[k]: v for k, v in by_name["state"].items()}
    by_name["param_groups"][0]["params"] = names
    fresh = wrap("reptile", bn_model(1), inner="adamw")
    fresh.load_state_dict(by_name)
    assert repr(fresh.state_dict()) == repr(saved)


# ---- resume: a fresh process continues bit for bit ---------------------------------------------

def through_a_file(obj):
    """What a fresh process gets back from torch.save: a weights_only load of the bytes."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


@settings(max_examples=25, deadline=None)
@given(kind=st.sampled_from(KINDS), inner=st.sampled_from(["sgd", "adamw"]), cut=st.integers(0, 9),
       poison=st.one_of(st.none(), st.integers(0, 11)), seed=st.integers(0, 2**16))
def test_state_dict_in_a_fresh_process_continues_bit_identically(kind, inner, cut, poison, seed):
    """From any step (mid-window, mid-meta-iteration, right after a skip) the saved wrapper, loaded
    into a fresh model and optimizer, goes on exactly as the uninterrupted run."""
    poisoned = frozenset() if poison is None else frozenset({poison})
    model = bn_model(seed)
    opt = wrap(kind, model, inner, on_nonfinite="skip", module=model)
    reference = train(model, opt, range(12), seed, poisoned)
    expected = state(model)

    model = bn_model(seed)
    opt = wrap(kind, model, inner, on_nonfinite="skip", module=model)
    first = train(model, opt, range(cut), seed, poisoned)
    saved = through_a_file({"model": model.state_dict(), "opt": opt.state_dict()})
    resumed_model = bn_model(seed + 1)  # another init: everything must come from the checkpoint
    resumed = wrap(kind, resumed_model, inner, on_nonfinite="skip", module=resumed_model)
    resumed_model.load_state_dict(saved["model"])
    resumed.load_state_dict(saved["opt"])
    rest = train(resumed_model, resumed, range(cut, 12), seed, poisoned)
    assert first + rest == reference
    assert same(state(resumed_model), expected)
    assert resumed.skipped_steps == (StepOutcome.SKIPPED in reference) * reference.count(StepOutcome.SKIPPED)
