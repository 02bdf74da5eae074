"""ReptileOptimizer as a torch.optim citizen: groups, dtypes, hooks, errors, checkpoints."""

import functools
import subprocess
import sys
import textwrap

import pytest
import torch

from reptile_opt import LerpSGD, NonFiniteError, ReptileOptimizer

from .helpers import clone_params, inner_step, run_plain, targets_for


def small_model(seed=0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 1))


def train(model, opt, steps, seed=1):
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x, y = torch.randn(5, 3, generator=g), torch.randn(5, 1, generator=g)
        opt.zero_grad()
        torch.nn.functional.mse_loss(model(x), y).backward()
        opt.step()


# --- argument checking -------------------------------------------------------------------


def sgd_over(model):
    return torch.optim.SGD(model.parameters(), lr=0.1)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(inner_steps=0), ValueError, "Invalid inner_steps: 0"),
        (dict(inner_steps=-2), ValueError, "Invalid inner_steps: -2"),
        (dict(inner_steps=2.0), TypeError, "Invalid inner_steps: 2.0"),
        (dict(inner_steps=True), TypeError, "Invalid inner_steps"),
        (dict(inner_steps=2, meta_lr=-0.1), ValueError, "Invalid meta_lr: -0.1"),
        (dict(inner_steps=2, meta_lr=float("nan")), ValueError, "Invalid meta_lr: nan"),
        (dict(inner_steps=2, meta_optimizer=3), TypeError, "Invalid meta_optimizer"),
        (dict(inner_steps=2, meta_optimizer=lambda params: params), TypeError,
         "the factory returned list"),
    ],
)
def test_invalid_arguments_raise_before_any_state_changes(kwargs, error, message):
    model = small_model()
    inner = sgd_over(model)
    before = [p.detach().clone() for p in model.parameters()]
    with pytest.raises(error, match=message):
        ReptileOptimizer(inner, **kwargs)
    assert all(torch.equal(b, p) for b, p in zip(before, model.parameters(), strict=True))
    assert not inner.state and len(inner.param_groups) == 1


def test_the_default_meta_lr_is_the_papers_beta_not_plain_training():
    model, reference = small_model(), small_model()
    opt = ReptileOptimizer(sgd_over(model), 2)
    assert isinstance(opt.meta_optimizer, LerpSGD) and opt.meta_optimizer.param_groups[0]["lr"] == 0.5
    plain = sgd_over(reference)
    train(model, opt, 4)
    train(reference, plain, 4)
    # β = 1 would land on the inner optimizer's own weights; the default does not.
    assert not any(torch.equal(a, b) for a, b in zip(model.parameters(), reference.parameters(), strict=True))


def test_inner_that_is_not_an_optimizer_is_refused():
    model = small_model()
    with pytest.raises(TypeError, match="Invalid inner optimizer: expected a torch.optim.Optimizer"):
        ReptileOptimizer(list(model.parameters()), 2)


# --- being a torch.optim.Optimizer ---------------------------------------------------------


def test_is_an_optimizer_sharing_the_inner_param_groups_and_state():
    model = small_model()
    inner = sgd_over(model)
    opt = ReptileOptimizer(inner, 3, 0.5)
    assert isinstance(opt, torch.optim.Optimizer)
    assert opt.param_groups is inner.param_groups and opt.state is inner.state
    opt.param_groups[0]["lr"] = 0.01
    assert inner.param_groups[0]["lr"] == 0.01


def test_lr_scheduler_on_the_wrapper_schedules_the_inner_lr():
    params = clone_params([torch.randn(3)])
    targets = targets_for(params)
    opt = ReptileOptimizer(torch.optim.SGD(params, lr=0.1), 2, 1.0)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    reference = clone_params(params)
    plain = torch.optim.SGD(reference, lr=0.1)
    for _ in range(3):
        inner_step(opt, params, targets)
        inner_step(plain, reference, targets)
        sched.step()
        plain.param_groups[0]["lr"] *= 0.5
    # β = 1 and an even step count: the wrapped run is the plain run with the same α schedule.
    inner_step(opt, params, targets)
    inner_step(plain, reference, targets)
    assert torch.equal(params[0], reference[0])
    assert opt.param_groups[0]["lr"] == pytest.approx(0.1 / 8)


def test_step_hooks_and_state_dict_hooks_run():
    model = small_model()
    opt = ReptileOptimizer(sgd_over(model), 2, 0.5)
    calls = []
    opt.register_step_pre_hook(lambda o, a, k: calls.append("pre"))
    opt.register_step_post_hook(lambda o, a, k: calls.append("post"))
    opt.register_state_dict_post_hook(lambda o, sd: {**sd, "extra": 1})
    opt.register_load_state_dict_pre_hook(lambda o, sd: {k: v for k, v in sd.items() if k != "extra"})
    opt.register_load_state_dict_post_hook(lambda o: calls.append("loaded"))
    train(model, opt, 2)
    assert calls == ["pre", "post", "pre", "post"]
    sd = opt.state_dict()
    assert sd["extra"] == 1
    opt.load_state_dict(sd)
    assert calls[-1] == "loaded"


def test_meta_step_counts_and_manual_meta_step():
    model = small_model()
    opt = ReptileOptimizer(sgd_over(model), 3, 0.5)
    train(model, opt, 7)
    assert (opt.inner_step_count, opt.meta_step_count) == (7, 2)
    opt.meta_step()  # a loop that counts for itself ends the iteration early
    assert opt.meta_step_count == 3
    for p, s in zip(model.parameters(), opt.meta_parameters(), strict=True):
        assert torch.equal(p, s) and p is not s
    train(model, opt, 3)
    assert opt.meta_step_count == 4


def test_several_param_groups_take_their_own_meta_lr():
    a, b = clone_params([torch.randn(3), torch.randn(2)])
    targets = targets_for([a, b])
    inner = torch.optim.SGD([{"params": [a]}, {"params": [b], "lr": 0.05}], lr=0.1)
    opt = ReptileOptimizer(inner, 2, meta_lr=0.5)
    opt.meta_optimizer.param_groups[1]["lr"] = 0.0
    a_before, b_before = a.detach().clone(), b.detach().clone()
    for _ in range(2):
        inner_step(opt, [a, b], targets)
    assert torch.equal(b, b_before)  # β = 0 in that group
    assert not torch.equal(a, a_before)


def test_frozen_parameters_and_parameters_without_gradient():
    model = small_model()
    model[0].weight.requires_grad_(False)
    frozen = model[0].weight.detach().clone()
    unused = torch.nn.Parameter(torch.randn(4))
    opt = ReptileOptimizer(torch.optim.Adam([*model.parameters(), unused], lr=0.1), 2, 0.5)
    unused_before = unused.detach().clone()
    train(model, opt, 4)
    assert torch.equal(model[0].weight, frozen)
    assert torch.equal(unused, unused_before)
    with torch.no_grad():  # a frozen weight edited by hand is not reset by the meta step
        model[0].weight.add_(1.0)
    train(model, opt, 2)
    assert torch.equal(model[0].weight, frozen + 1.0)
    assert torch.equal(list(opt.meta_parameters())[0], frozen + 1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_dtypes(dtype):
    params = clone_params([torch.randn(4, 3).to(dtype), torch.randn(3).to(dtype)])
    targets = targets_for(params)
    opt = ReptileOptimizer(torch.optim.SGD(params, lr=0.1), 2, 0.5)
    explored, _ = run_plain(params, targets, "sgd", 0.1, 2)
    start = [p.detach().clone() for p in params]
    for _ in range(2):
        inner_step(opt, params, targets)
    for p, s, e in zip(params, start, explored, strict=True):
        assert p.dtype == dtype
        assert torch.equal(p.detach(), torch.lerp(s, e, 0.5))


def test_add_param_group_gets_meta_weights_and_a_meta_group():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model[0].parameters(), lr=0.1), 2, 0.5)
    opt.add_param_group({"params": model[2].parameters(), "lr": 0.01})
    assert len(opt.inner.param_groups) == 2 and opt.param_groups[1]["lr"] == 0.01
    assert len(opt.meta_optimizer.param_groups) == 2
    assert len(list(opt.meta_parameters())) == 4
    start = model[2].weight.detach().clone()
    train(model, opt, 2)
    assert not torch.equal(model[2].weight, start)


def test_buffers_follow_the_inner_trajectory():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 1))
    opt = ReptileOptimizer(sgd_over(model), 2, 0.0)
    train(model, opt, 2)
    assert model[1].num_batches_tracked.item() == 2  # not reset by the meta step


def test_reset_inner_state_clears_the_inner_optimizer_at_each_meta_step():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 2, 0.5,
                           reset_inner_state=True)
    train(model, opt, 1)
    assert len(opt.inner.state) == 4
    train(model, opt, 1)
    assert not any(opt.inner.state.values())  # every entry empty: a fresh Adam


# --- non-finite values ---------------------------------------------------------------------


def test_non_finite_weights_raise_and_restore_the_meta_weights():
    model = small_model()
    opt = ReptileOptimizer(sgd_over(model), 3, 0.5)
    train(model, opt, 3)
    meta = [s.clone() for s in opt.meta_parameters()]
    train(model, opt, 2)
    with torch.no_grad():
        model[0].weight[0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match="non-finite weights"):
        train(model, opt, 1)
    for m, s, p in zip(meta, opt.meta_parameters(), model.parameters(), strict=True):
        assert torch.equal(m, s) and torch.equal(m, p)
    train(model, opt, 3)  # training goes on from the restored weights
    assert opt.meta_step_count == 2


def test_non_finite_loss_from_a_closure_raises_at_the_meta_step():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), 2, 0.5)
    meta = [s.clone() for s in opt.meta_parameters()]

    def closure():
        opt.zero_grad()
        loss = model(torch.randn(2, 3)).sum() * float("nan")
        loss.backward()
        return loss

    opt.step(closure)
    with pytest.raises(NonFiniteError, match="non-finite loss"):
        opt.step(closure)
    assert all(torch.equal(m, p) for m, p in zip(meta, model.parameters(), strict=True))


def test_fp16_norm_overflow_is_not_mistaken_for_a_non_finite_weight():
    from reptile_opt.functional import all_finite

    big = torch.full((64,), 300.0, dtype=torch.float16)  # finite, but 300² overflows float16
    assert all_finite([big])
    assert not all_finite([big, torch.tensor([float("nan")], dtype=torch.float16)])


# --- checkpoints ---------------------------------------------------------------------------


@pytest.mark.parametrize("meta", [None, functools.partial(torch.optim.Adam, lr=0.01)])
def test_state_dict_round_trip_in_process(tmp_path, meta):
    model = small_model()
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 3, meta_optimizer=meta)
    train(model, opt, 4)
    path = tmp_path / "opt.pt"
    torch.save({"model": model.state_dict(), "opt": opt.state_dict()}, path)

    clone = small_model(seed=5)
    clone_opt = ReptileOptimizer(torch.optim.Adam(clone.parameters(), lr=0.01), 3, meta_optimizer=meta)
    ckpt = torch.load(path, weights_only=True)
    clone.load_state_dict(ckpt["model"])
    clone_opt.load_state_dict(ckpt["opt"])
    assert clone_opt.param_groups is clone_opt.inner.param_groups  # still shared after loading
    assert clone_opt.state is clone_opt.inner.state
    train(model, opt, 5, seed=7)
    train(clone, clone_opt, 5, seed=7)
    for a, b in zip(model.parameters(), clone.parameters(), strict=True):
        assert torch.equal(a, b)
    assert (clone_opt.inner_step_count, clone_opt.meta_step_count) == (9, 3)


def test_load_state_dict_refuses_a_mismatched_checkpoint():
    model = small_model()
    opt = ReptileOptimizer(sgd_over(model), 2)
    other = ReptileOptimizer(torch.optim.SGD(model[0].parameters(), lr=0.1), 2)
    with pytest.raises(ValueError, match="param_shapes"):
        opt.load_state_dict(other.state_dict())
    with pytest.raises(ValueError, match="not an optimizer state_dict"):
        opt.load_state_dict({"inner": {}})


RESUME_SCRIPT = textwrap.dedent(
    """
    import functools, sys, torch
    from reptile_opt import ReptileOptimizer
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 4,
                           meta_optimizer=functools.partial(torch.optim.SGD, lr=0.5, momentum=0.9))
    mode, path, start, stop = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    if mode == "resume":
        ckpt = torch.load(path, weights_only=True)
        model.load_state_dict(ckpt["model"]); opt.load_state_dict(ckpt["opt"])
    for step in range(start, stop):
        g = torch.Generator().manual_seed(step)
        x, y = torch.randn(6, 3, generator=g), torch.randn(6, 1, generator=g)
        opt.zero_grad(); torch.nn.functional.mse_loss(model(x), y).backward(); opt.step()
    torch.save({"model": model.state_dict(), "opt": opt.state_dict()}, path)
    """
)


def test_resume_in_a_fresh_process_mid_iteration_is_bit_exact(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(RESUME_SCRIPT)

    def run(*args):
        subprocess.run([sys.executable, str(script), *map(str, args)], check=True)

    run("fresh", tmp_path / "straight.pt", 0, 13)
    run("fresh", tmp_path / "resumed.pt", 0, 6)  # stops in the middle of meta-iteration 2
    run("resume", tmp_path / "resumed.pt", 6, 13)
    straight = torch.load(tmp_path / "straight.pt", weights_only=True)
    resumed = torch.load(tmp_path / "resumed.pt", weights_only=True)
    for key, value in straight["model"].items():
        assert torch.equal(value, resumed["model"][key]), key
    for key, entry in straight["opt"]["state"].items():
        assert torch.equal(entry["reptile.meta_weight"], resumed["opt"]["state"][key]["reptile.meta_weight"])


def test_closure_based_inner_optimizer_lbfgs():
    model = small_model()
    x, y = torch.randn(5, 3), torch.randn(5, 1)
    opt = ReptileOptimizer(torch.optim.LBFGS(model.parameters(), lr=0.5, max_iter=3), 2, 1.0)
    reference = small_model()
    plain = torch.optim.LBFGS(reference.parameters(), lr=0.5, max_iter=3)

    def closure_for(net, optimizer):
        def closure():
            optimizer.zero_grad()
            loss = torch.nn.functional.mse_loss(net(x), y)
            loss.backward()
            return loss
        return closure

    for _ in range(4):
        loss = opt.step(closure_for(model, opt))
        plain.step(closure_for(reference, plain))
        assert torch.isfinite(loss)
    assert opt.meta_step_count == 2
    for a, b in zip(model.parameters(), reference.parameters(), strict=True):  # β = 1: LBFGS's own trajectory
        assert torch.equal(a, b)


def test_mixed_dtypes_in_one_group():
    params = clone_params([torch.randn(3), torch.randn(2).bfloat16(), torch.randn(2).double()])
    targets = targets_for(params)
    start = [p.detach().clone() for p in params]
    explored, _ = run_plain(params, targets, "sgd", 0.1, 2)
    opt = ReptileOptimizer(torch.optim.SGD(params, lr=0.1), 2, 0.5)
    for _ in range(2):
        inner_step(opt, params, targets)
    for p, s, e in zip(params, start, explored, strict=True):
        assert torch.equal(p.detach(), torch.lerp(s, e, 0.5))
