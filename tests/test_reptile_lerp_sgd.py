"""LerpSGD, the default meta optimizer: a torch.optim citizen whose step is the lerp.

Its step runs through torch's own Optimizer.step wrapper, so hooks, the profiler and LR
schedulers see the meta step without reptile_opt copying any of torch.optim's internals.
"""

import copy
import functools
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import reptile_opt
from reptile_opt import LerpSGD, ReptileOptimizer
from reptile_opt.testing import strategies as rst

from .helpers import batch, small_model


def train(model, opt, steps, seed=0):
    for s in range(steps):
        x, y = batch(seed + s)
        opt.zero_grad()
        torch.nn.functional.mse_loss(model(x), y).backward()
        opt.step()


@given(params=rst.param_lists(dtype=rst.float_dtypes()), lr=rst.meta_lrs(), seed=st.integers(0, 2**32 - 1))
def test_step_is_the_lerp_and_sgd_on_the_pseudo_gradient(params, lr, seed):
    weights = [p.detach().clone() for p in params]
    generator = torch.Generator().manual_seed(seed)
    targets = [torch.randn(w.shape, dtype=w.dtype, generator=generator) for w in weights]
    expected = [torch.lerp(w, t, lr) for w, t in zip(weights, targets, strict=True)]
    sgd_weights = [w.clone().requires_grad_() for w in weights]
    for w, t in zip(sgd_weights, targets, strict=True):
        w.grad = w.detach() - t
    torch.optim.SGD(sgd_weights, lr=lr).step()
    LerpSGD(weights, lr=lr).step_toward([targets])
    for w, e, s in zip(weights, expected, sgd_weights, strict=True):
        assert torch.equal(w, e)
        tol = 1e-6 if w.dtype == torch.float32 else 1e-14
        torch.testing.assert_close(w, s.detach(), rtol=tol, atol=tol)


def test_none_targets_leave_their_parameters_and_mismatches_are_refused():
    a, b = torch.zeros(2), torch.zeros(3)
    opt = LerpSGD([a, b], lr=0.5)
    opt.step_toward([[torch.ones(2), None]])
    assert torch.equal(a, torch.full((2,), 0.5)) and torch.equal(b, torch.zeros(3))
    with pytest.raises(ValueError, match="1 targets for 2 parameters"):
        opt.step_toward([[torch.ones(2)]])
    with pytest.raises(ValueError, match="2 target lists for 1 param groups"):
        opt.step_toward([[], []])
    with pytest.raises(RuntimeError, match="no targets to move toward; call step_toward"):
        opt.step()  # Optimizer.step()'s signature: the targets come through step_toward
    with pytest.raises(ValueError, match="Invalid lr: -1.0"):
        LerpSGD([a], lr=-1.0)


def test_the_profiler_names_the_meta_step():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        train(model, opt, 2)
    names = [e.name for e in prof.events()]
    assert names.count("Optimizer.step#LerpSGD.step") == 1
    assert names.count("Optimizer.step#SGD.step") == 2  # the inner steps


def test_a_beta_scheduler_stepped_after_the_meta_step_does_not_warn():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    sched = torch.optim.lr_scheduler.LinearLR(opt.meta_optimizer, 1.0, 0.0, total_iters=4)
    opt.register_meta_step_post_hook(lambda o: sched.step())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "lr_scheduler.step() before optimizer.step()" would raise
        train(model, opt, 4)
    assert opt.meta_optimizer.param_groups[0]["lr"] == pytest.approx(0.5 * (1 - 2 / 4))  # 2 meta steps


def test_a_meta_step_before_the_scheduler_is_seen_by_its_bookkeeping():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    sched = torch.optim.lr_scheduler.StepLR(opt.meta_optimizer, 1)
    with pytest.warns(UserWarning, match="before `optimizer.step\\(\\)`"):
        sched.step()  # no meta step yet: torch warns, as for any optimizer
    assert not getattr(opt.meta_optimizer, "_opt_called", False)


def test_state_dict_round_trip():
    weights = [torch.zeros(3)]
    opt = LerpSGD(weights, lr=0.3)
    sched = torch.optim.lr_scheduler.StepLR(opt, 1, gamma=0.5)
    opt.step_toward([[torch.ones(3)]])
    sched.step()
    clone = LerpSGD([torch.zeros(3)], lr=0.9)
    clone.load_state_dict(copy.deepcopy(opt.state_dict()))
    assert clone.param_groups[0]["lr"] == pytest.approx(0.15)


def test_an_explicit_sgd_meta_optimizer_steps_on_the_pseudo_gradient():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2,
                           meta_optimizer=functools.partial(torch.optim.SGD, lr=0.5))
    seen = []
    opt.meta_optimizer.register_step_pre_hook(
        lambda o, a, k: seen.append([m.grad is not None for m in o.param_groups[0]["params"]]))
    reference = small_model()
    ref_opt = ReptileOptimizer(torch.optim.SGD(reference.parameters(), lr=0.1), 2, 0.5)
    train(model, opt, 4)
    train(reference, ref_opt, 4)
    assert seen and all(all(flags) for flags in seen)  # .grad = θ_meta − θᴸ, then SGD's own step
    assert all(m.grad is None for m in opt.meta_parameters())  # freed afterwards
    for a, b in zip(model.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)  # the lerp, up to rounding


def test_no_private_optimizer_machinery_is_copied():
    copied = ("_global_optimizer_pre_hooks", "_global_optimizer_post_hooks", "_optimizer_step_pre_hooks",
              "_optimizer_step_post_hooks", "_opt_called",
              "_group_tensors_by_device_and_dtype")
    sources = {p.name: p.read_text() for p in Path(reptile_opt.__file__).parent.rglob("*.py")}
    assert not {name: [c for c in copied if c in text] for name, text in sources.items()
                if any(c in text for c in copied)}


def test_import_does_not_import_dynamo():
    code = ("import sys, reptile_opt, reptile_opt.func, reptile_opt.functional, reptile_opt.lerp_sgd; "
            "assert 'torch._dynamo' not in sys.modules, 'imported torch._dynamo'")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("shape", [(1,), (3, 1), (1, 3), ()])
def test_a_target_that_would_broadcast_is_refused_before_any_weight_moves(shape):
    a, b = torch.zeros(3), torch.zeros(3)
    opt = LerpSGD([a, b], lr=0.5)
    seen = []
    opt.register_step_pre_hook(lambda o, args, kwargs: seen.append(True))
    with pytest.raises(ValueError, match=r"target 1 of param group 0 has shape \(.*\), but its parameter's is \(3,\)"):
        opt.step_toward([[torch.ones(3), torch.ones(shape)]])
    assert torch.equal(a, torch.zeros(3)) and torch.equal(b, torch.zeros(3)) and seen == []
