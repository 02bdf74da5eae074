"""What the wrappers promise that torch.optim users take for granted: reading the state changes
nothing, the meta weights follow the model, a reset is a fresh inner optimizer, nested wrappers
save and load, copies are independent, and every silent mistake is a one-line error."""

import copy
import functools
import pickle

import pytest
import torch
from timm.optim import MADGRAD, Adafactor, Adan, Lamb
from timm.optim.kron import Kron

from reptile_opt import FirstOrderMAML, GradientAccumulation, NonFiniteError, ReptileOptimizer, StepOutcome

from .helpers import small_model

STEPS = 12


@pytest.fixture(autouse=True)
def eager_kron(monkeypatch):
    """Kron torch.compiles its helpers per parameter shape (seconds each on a CPU); eager here."""
    monkeypatch.setattr("timm.optim.kron.has_dynamo", False)


def data(steps=STEPS, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(4, 3, generator=g), torch.randn(4, 1, generator=g)) for _ in range(steps)]


def fit(model, opt, batches, *, read_state=False, scheduler=None):
    for x, y in batches:
        opt.zero_grad()
        torch.nn.functional.mse_loss(model(x), y).backward()
        opt.step()
        if scheduler is not None:
            scheduler.step()
        if read_state:
            opt.state_dict()
    return [p.detach().clone() for p in model.parameters()]


INNERS = {
    "lamb": lambda p: Lamb(p, lr=0.01),
    "adan": lambda p: Adan(p, lr=0.01),
    "madgrad": lambda p: MADGRAD(p, lr=0.01),
    "adafactor_relative": lambda p: Adafactor(p, lr=None, weight_decay=0.1),
    "kron": lambda p: Kron(p, lr=0.01, preconditioner_update_probability=0.5),
    "nested_accumulation": lambda p: GradientAccumulation(torch.optim.Adam(p, lr=0.01), 2),
}
WRAPPERS = {
    "reptile": lambda inner, reset: ReptileOptimizer(inner, 3, reset_inner_state=reset),
    "fomaml": lambda inner, reset: FirstOrderMAML(inner, 3, reset_inner_state=reset),
    "accumulation": lambda inner, reset: GradientAccumulation(inner, 3),
}


@pytest.mark.parametrize("reset", [False, True])
@pytest.mark.parametrize("wrapper", WRAPPERS)
@pytest.mark.parametrize("inner", INNERS)
def test_state_dict_only_reads(inner, wrapper, reset):
    if wrapper == "accumulation" and (reset or inner == "nested_accumulation"):
        pytest.skip("GradientAccumulation has no reset and does not nest in itself")
    runs = []
    for read_state in (False, True):
        torch.manual_seed(0)
        model = small_model()
        opt = WRAPPERS[wrapper](INNERS[inner](model.parameters()), reset)
        groups = copy.deepcopy([{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups])
        if read_state:
            opt.state_dict()  # before the first step, too
            assert [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups] == groups
        runs.append(fit(model, opt, data(), read_state=read_state))
    assert all(torch.equal(a, b) for a, b in zip(*runs, strict=True))


def test_a_load_after_building_the_optimizer_is_where_meta_training_starts():
    pretrained = small_model(seed=7).state_dict()
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), 2, 0.5)
    model.load_state_dict(pretrained)  # the ordinary order: model, optimizer, then the weights
    fit(model, opt, data(4))
    assert opt.meta_step_count == 2
    assert all(torch.equal(p, pretrained[n]) for n, p in model.named_parameters())


def test_a_write_at_a_boundary_is_kept_and_a_write_inside_an_iteration_is_explored():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), 2, 0.5)
    fit(model, opt, data(2))  # one meta-iteration: a boundary now
    with torch.no_grad():
        model[0].weight.clamp_(-0.1, 0.1)
    clamped = model[0].weight.detach().clone()
    fit(model, opt, data(2))
    assert torch.equal(model[0].weight, clamped)  # the clamp is the start, not pulled back
    fit(model, opt, data(1))  # inside the next iteration
    with torch.no_grad():
        model[0].weight.fill_(1.0)
    fit(model, opt, data(1))  # the meta step moves half way toward the write
    torch.testing.assert_close(model[0].weight, (clamped + 1.0) / 2, rtol=0, atol=1e-7)


@pytest.mark.parametrize("name", ["lamb", "adan"])
def test_reset_inner_state_is_a_fresh_inner_optimizer_group_counters_included(name):
    model = small_model()
    opt = ReptileOptimizer(INNERS[name](model.parameters()), 3, 1.0, reset_inner_state=True)
    after = fit(model, opt, data(9))
    reference = small_model()
    for start in range(0, 9, 3):  # β = 1: each meta-iteration is a fresh optimizer's 3 steps
        fit(reference, INNERS[name](reference.parameters()), data(9)[start:start + 3])
    assert all(torch.equal(a, b) for a, b in zip(after, reference.parameters(), strict=True))


def poisoned(batches, index):
    x, y = batches[index]
    return [*batches[:index], (x * float("nan"), y), *batches[index + 1:]]


def test_a_skipped_meta_iteration_resets_the_inner_state_too():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9), 2, 0.5,
                           reset_inner_state=True, on_nonfinite="skip")
    fit(model, opt, poisoned(data(2), 1))
    assert opt.skipped_steps == 1 and not any(opt.inner.state.values())


def test_reptile_over_gradient_accumulation_counts_windows_and_resumes(tmp_path):
    def build(model):
        return ReptileOptimizer(GradientAccumulation(torch.optim.Adam(model.parameters(), lr=0.01), 2), 2, 0.5)

    model = small_model()
    opt = build(model)
    fit(model, opt, data(3))
    assert (opt.meta_step_count, opt.inner_step_count, opt.inner.window_count) == (0, 1, 1)
    fit(model, opt, data(4)[3:])
    assert (opt.meta_step_count, opt.inner.micro_step_count) == (1, 0)  # after two whole windows
    fit(model, opt, data(7)[4:])  # mid-window and mid-iteration
    torch.save({"model": model.state_dict(), "opt": opt.state_dict()}, tmp_path / "ckpt.pt")
    straight = fit(model, opt, data(12)[7:])

    resumed = small_model(seed=3)
    resumed_opt = build(resumed)
    checkpoint = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    resumed.load_state_dict(checkpoint["model"])
    resumed_opt.load_state_dict(checkpoint["opt"])
    assert all(torch.equal(a, b) for a, b in zip(straight, fit(resumed, resumed_opt, data(12)[7:]), strict=True))


def test_a_meta_step_that_writes_non_finite_weights_is_not_taken():
    model = small_model()
    start = [p.detach().clone() for p in model.parameters()]
    # Adam with eps 0 on a zero pseudo-gradient (inner lr 0) writes 0/0 = NaN into the weights
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), 1,
                           meta_optimizer=functools.partial(torch.optim.Adam, lr=0.1, eps=0.0), on_nonfinite="skip")
    fit(model, opt, data(2))
    assert (opt.meta_step_count, opt.skipped_steps) == (0, 2)
    assert all(torch.equal(a, b) for a, b in zip(start, model.parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(start, opt.meta_parameters(), strict=True))
    strict = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), 1,
                              meta_optimizer=functools.partial(torch.optim.Adam, lr=0.1, eps=0.0))
    with pytest.raises(NonFiniteError, match="meta step 1"):
        fit(model, strict, data(1))


@pytest.mark.parametrize("wrapper", WRAPPERS)
def test_a_deepcopy_with_a_scheduler_attached_is_independent_and_pickles(wrapper):
    model = small_model()
    opt = WRAPPERS[wrapper](torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9), False)
    scheduler = torch.optim.lr_scheduler.StepLR(opt, 2)
    fit(model, opt, data(2), scheduler=scheduler)
    twin, twin_opt = copy.deepcopy((model, opt))
    before = [p.detach().clone() for p in model.parameters()]
    trained = fit(twin, twin_opt, data(3))
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(before, trained, strict=True))
    restored = pickle.loads(pickle.dumps(opt))
    assert type(restored) is type(opt) and restored.state_dict().keys() == opt.state_dict().keys()


@pytest.mark.parametrize("wrapper", ["reptile", "fomaml"])
def test_a_float_nan_from_a_closure_is_caught(wrapper):
    model = small_model()
    opt = WRAPPERS[wrapper](torch.optim.SGD(model.parameters(), lr=0.1), False)
    x, y = data(1)[0]

    def closure():
        opt.zero_grad()
        torch.nn.functional.mse_loss(model(x), y).backward()
        return float("nan")

    with pytest.raises(NonFiniteError, match="non-finite loss"):
        for _ in range(4):  # FirstOrderMAML's meta step is the step after its 3 inner steps
            opt.step(closure)


def test_a_master_weights_checkpoint_is_refused_without_master_weights():
    model = small_model().to(torch.bfloat16)
    saved = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, master_weights=True)
    fit_bf16 = [(x.bfloat16(), y.bfloat16()) for x, y in data(1)]
    fit(model, saved, fit_bf16)
    plain = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    with pytest.raises(ValueError, match="master_weights"):
        plain.load_state_dict(saved.state_dict())


def test_meta_lr_beside_a_meta_optimizer_is_refused():
    model = small_model()
    with pytest.raises(ValueError, match=r"Invalid meta_lr: 0.1 .* functools.partial\(torch.optim.SGD, lr=0.1\)"):
        ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.1,
                         meta_optimizer=functools.partial(torch.optim.SGD))


def test_the_inner_state_dicts_top_level_keys_are_carried():
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 1))
    opt = ReptileOptimizer(Kron(model.parameters(), lr=0.01, preconditioner_update_probability=0.5), 2)
    fit(model, opt, data(3))
    saved = opt.state_dict()
    assert saved["rng_state"] == opt.inner.state_dict()["rng_state"]  # Kron's preconditioner-update RNG
    twin = copy.deepcopy(model)
    twin_opt = ReptileOptimizer(Kron(twin.parameters(), lr=0.01, preconditioner_update_probability=0.5), 2)
    fit(twin, twin_opt, data(5))  # another RNG state
    twin_opt.load_state_dict(saved)
    assert twin_opt.inner.state_dict()["rng_state"] == saved["rng_state"]


def test_a_parameter_listed_twice_is_averaged_once():
    model = torch.nn.Linear(3, 1)
    with pytest.warns(UserWarning, match="duplicate"):
        inner = torch.optim.SGD([model.weight, model.weight, model.bias], lr=0.1)
    opt = GradientAccumulation(inner, 2)
    reference = copy.deepcopy(model)
    with pytest.warns(UserWarning, match="duplicate"):  # torch's SGD steps it twice: so does the reference
        ref_opt = torch.optim.SGD([reference.weight, reference.weight, reference.bias], lr=0.1)
    batches = data(2)
    fit(model, opt, batches)
    x = torch.cat([b[0] for b in batches])
    y = torch.cat([b[1] for b in batches])
    fit(reference, ref_opt, [(x, y)])
    assert opt.window_count == 1
    assert opt.last_outcome is StepOutcome.STEPPED
    torch.testing.assert_close(model.weight, reference.weight, rtol=0, atol=1e-6)
