"""Regression tests for ReptileOptimizer's hardening: each fails on the code before it."""

import copy
import functools
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

import reptile_opt
from reptile_opt import GradientAccumulation, NonFiniteError, ReptileOptimizer

from .helpers import batch, small_model, wrapper_header

mse = torch.nn.functional.mse_loss


def train(model, opt, steps, seed=1):
    for s in range(steps):
        x, y = batch(seed * 1000 + s)
        opt.zero_grad()
        mse(model(x.to(next(model.parameters()).dtype)), y.to(next(model.parameters()).dtype)).backward()
        opt.step()


def poisoned_step(model, opt, only=None):
    """One inner step whose gradients are NaN (all of them, or only ``only``'s)."""
    x, y = batch(99)
    opt.zero_grad()
    mse(model(x), y).backward()
    for p in model.parameters():
        if only is None or p is only:
            p.grad.fill_(float("nan"))
    opt.step()


def same(xs, ys):
    return all(torch.equal(a, b) for a, b in zip(xs, ys, strict=True))


# --- recovery after NonFiniteError -----------------------------------------------------------


def test_adam_inner_recovers_after_a_caught_non_finite_error():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 2, 0.5)
    train(model, opt, 2)
    meta = [s.clone() for s in opt.meta_parameters()]
    train(model, opt, 1)
    with pytest.raises(NonFiniteError, match="non-finite weights"):
        poisoned_step(model, opt)
    assert same(meta, model.parameters()) and same(meta, opt.meta_parameters())
    # every moment was NaN: made finite now, and dropped at the next inner step (which starts Adam afresh)
    assert all(torch.isfinite(t).all() for s in opt.inner.state.values() for t in s.values())
    train(model, opt, 4, seed=2)  # training goes on (the NaN moments used to poison it again)
    assert opt.meta_step_count == 3
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_only_the_non_finite_inner_state_is_dropped():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 2, 0.5)
    train(model, opt, 1)
    kept = model[2].weight
    healthy = opt.state[kept]["exp_avg"].clone()
    with pytest.raises(NonFiniteError):
        poisoned_step(model, opt, only=model[0].weight)
    assert opt.state[model[0].weight] == {}  # dropped: its Adam starts afresh
    assert kept in opt.state and torch.isfinite(opt.state[kept]["exp_avg"]).all()
    assert not torch.equal(opt.state[kept]["exp_avg"], healthy)  # it took the second step's moment
    train(model, opt, 1, seed=5)
    assert opt.state[model[0].weight]["step"] == 1  # started afresh
    assert opt.state[kept]["step"] == 3


def test_skip_policy_skips_counts_and_goes_on():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 2, 0.5, on_nonfinite="skip")
    train(model, opt, 2)
    meta = [s.clone() for s in opt.meta_parameters()]
    train(model, opt, 1)
    poisoned_step(model, opt)  # no error
    assert (opt.meta_step_count, opt.skipped_steps) == (1, 1)
    assert same(meta, model.parameters()) and same(meta, opt.meta_parameters())
    train(model, opt, 2, seed=3)
    assert (opt.meta_step_count, opt.skipped_steps) == (2, 1)
    assert not same(meta, model.parameters())


def test_skip_policy_raises_after_max_consecutive_skips_and_a_good_step_resets_the_count():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 1, 0.5, on_nonfinite="skip",
                           max_consecutive_skips=2)
    poisoned_step(model, opt)
    poisoned_step(model, opt)
    train(model, opt, 1)  # a good meta step: the count starts again
    poisoned_step(model, opt)
    poisoned_step(model, opt)
    assert opt.skipped_steps == 4
    with pytest.raises(NonFiniteError, match="after 2 consecutive skipped meta steps"):
        poisoned_step(model, opt)
    assert same(model.parameters(), opt.meta_parameters())
    poisoned_step(model, opt)  # after the error the count starts again
    assert opt.skipped_steps == 5


def test_consecutive_skips_survive_a_checkpoint(tmp_path):
    def make():
        model = small_model()
        return model, ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 1, 0.5,
                                       on_nonfinite="skip", max_consecutive_skips=2)

    model, opt = make()
    poisoned_step(model, opt)
    poisoned_step(model, opt)
    torch.save(opt.state_dict(), tmp_path / "o.pt")
    model2, opt2 = make()
    opt2.load_state_dict(torch.load(tmp_path / "o.pt", weights_only=True))
    assert opt2.skipped_steps == 2
    with pytest.raises(NonFiniteError, match="consecutive"):
        poisoned_step(model2, opt2)


def test_check_finite_false_is_the_bare_lerp():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 1, 0.5, check_finite=False)
    poisoned_step(model, opt)  # no check, no error: the NaN reaches the meta weights
    assert opt.meta_step_count == 1
    assert all(torch.isnan(s).all() for s in opt.meta_parameters())


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(on_nonfinite="ignore"), ValueError, "Invalid on_nonfinite: 'ignore'"),
        (dict(check_finite=1), TypeError, "Invalid check_finite: 1"),
        (dict(on_nonfinite="skip", check_finite=False), ValueError, "needs check_finite=True"),
        (dict(max_consecutive_skips=0), ValueError, "Invalid max_consecutive_skips: 0"),
        (dict(foreach="yes"), TypeError, "Invalid foreach: 'yes'"),
        (dict(reset_inner_state=None), TypeError, "Invalid reset_inner_state: None"),
    ],
)
def test_policy_arguments_are_checked(kwargs, error, message):
    model = small_model()
    with pytest.raises(error, match=message):
        ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, **kwargs)


# --- the pending non-finite loss flag ------------------------------------------------------


def closure_adding(model, opt, constant):
    """A closure whose loss is shifted by ``constant``: a NaN loss with finite gradients."""
    x, y = batch(5)

    def closure():
        opt.zero_grad()
        loss = mse(model(x), y) + constant
        loss.backward()
        return loss
    return closure


def test_a_pending_non_finite_loss_survives_a_checkpoint(tmp_path):
    def make():
        model = small_model()
        return model, ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 3, 0.5)

    model, opt = make()
    opt.step(closure_adding(model, opt, float("nan")))
    assert all(torch.isfinite(p).all() for p in model.parameters())
    torch.save({"model": model.state_dict(), "opt": opt.state_dict()}, tmp_path / "c.pt")
    ckpt = torch.load(tmp_path / "c.pt", weights_only=True)
    model2, opt2 = make()
    model2.load_state_dict(ckpt["model"])
    opt2.load_state_dict(ckpt["opt"])
    opt2.step(closure_adding(model2, opt2, 0.0))
    with pytest.raises(NonFiniteError, match="non-finite loss"):
        opt2.step(closure_adding(model2, opt2, 0.0))  # where the uninterrupted run raises too


# --- model.to / model.double after the optimizer is built ------------------------------------


@pytest.mark.parametrize("meta", [None, functools.partial(torch.optim.Adam, lr=0.01)])
def test_model_double_before_the_first_step_matches_a_double_model(meta):
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, meta_optimizer=meta)
    model.double()
    train(model, opt, 4)
    assert all(s.dtype == torch.float64 for s in opt.meta_parameters())

    reference = small_model().double()
    ref_opt = ReptileOptimizer(torch.optim.SGD(reference.parameters(), lr=0.1), 2,
                               meta_optimizer=meta)
    train(reference, ref_opt, 4)
    assert same(model.parameters(), reference.parameters())


def test_model_double_after_meta_steps_moves_the_meta_optimizer_state_too():
    model = small_model()
    adam = functools.partial(torch.optim.Adam, lr=0.01)
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, meta_optimizer=adam)
    train(model, opt, 2)
    model.double()
    train(model, opt, 2, seed=2)
    assert opt.meta_step_count == 2
    for s in opt.meta_parameters():
        state = opt.meta_optimizer.state[s]
        assert s.dtype == state["exp_avg"].dtype == state["exp_avg_sq"].dtype == torch.float64
    sd = opt.state_dict()
    assert all(entry["reptile.meta_weight"].dtype == torch.float64 for entry in sd["state"].values())


# --- groups added to the inner optimizer -----------------------------------------------------


def test_a_group_added_through_the_inner_optimizer_is_meta_stepped():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model[0].parameters(), lr=0.1), 2, meta_lr=0.0)
    opt.inner.add_param_group({"params": list(model[2].parameters()), "lr": 0.05})
    start = [p.detach().clone() for p in model.parameters()]
    train(model, opt, 2)
    assert same(start, model.parameters())  # β = 0: the identity for the added group too
    assert len(opt.meta_optimizer.param_groups) == 2 and len(list(opt.meta_parameters())) == 4


def test_a_parameter_slipped_into_an_existing_group_is_refused():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model[0].parameters(), lr=0.1), 2, 0.5)
    opt.inner.param_groups[0]["params"].append(model[2].weight)
    with pytest.raises(RuntimeError, match="add_param_group"):
        train(model, opt, 1)


# --- load_state_dict consistency -------------------------------------------------------------


def trained(inner_steps=3, steps=4, meta=None, inner=torch.optim.SGD):
    model = small_model()
    opt = ReptileOptimizer(inner(model.parameters(), lr=0.01), inner_steps, meta_optimizer=meta)
    train(model, opt, steps)
    return model, opt


def test_a_checkpoint_of_another_inner_steps_is_refused():
    """inner_steps fixes the trajectory (where the meta steps fall): a checkpoint of another is refused."""
    _, saved = trained(inner_steps=3, steps=4)
    model, opt = trained(inner_steps=2, steps=0)
    with pytest.raises(ValueError, match="inner_steps 3, but this optimizer's is 2"):
        opt.load_state_dict(saved.state_dict())
    assert (opt.inner_steps, opt.inner_step_count) == (2, 0)


def header(state_dict):
    """The wrapper's own entries of a one-group state_dict (docs: the wrapper contract)."""
    assert len(state_dict["param_groups"]) == 1
    return wrapper_header(state_dict)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda sd: header(sd).update(steps_in_iteration=3),
         r"steps_in_iteration 3 must be at most 2 \(inner_steps 3\)"),
        (lambda sd: header(sd).update(inner_steps=1), "inner_steps 1, but this optimizer's is 3"),
        (lambda sd: header(sd).update(meta_step_count=-1), "meta_step_count -1"),
        (lambda sd: header(sd).update(inner_step_count=0), "exceeds inner_step_count 0"),
        (lambda sd: header(sd).update(skipped_steps=1.5), "skipped_steps 1.5"),
        (lambda sd: header(sd).update(inner_steps=0), "inner_steps 0"),
        (lambda sd: sd["state"][1]["reptile.meta_weight"].fill_(float("nan")), "meta_weight values are not all"),
        (lambda sd: sd["state"][1].pop("reptile.meta_weight"), "a meta_weight of shape NoneType"),
        (lambda sd: header(sd).update(losses_finite="yes"), "losses_finite"),
    ],
)
def test_inconsistent_checkpoints_are_refused_before_anything_changes(edit, message):
    _, saved = trained()
    sd = copy.deepcopy(saved.state_dict())
    edit(sd)
    model, opt = trained(steps=0)
    before = copy.deepcopy(opt.state_dict())
    with pytest.raises(ValueError, match=message):
        opt.load_state_dict(sd)
    after = opt.state_dict()
    assert repr(after) == repr(before)


def test_a_meta_optimizer_state_of_another_kind_is_refused():
    _, with_adam = trained(meta=functools.partial(torch.optim.Adam, lr=0.01))
    _, opt = trained(steps=0)
    with pytest.raises(ValueError, match="meta_optimizer_type Adam state, but the meta optimizer here is LerpSGD"):
        opt.load_state_dict(with_adam.state_dict())
    _, adam_inner = trained(inner=torch.optim.Adam)
    with pytest.raises(ValueError, match="inner_type Adam state, but the inner optimizer here is SGD"):
        opt.load_state_dict(adam_inner.state_dict())


@pytest.mark.parametrize("edit, message", [
    (lambda sd: header(sd).pop("version"), "version None; this reptile_opt reads version 2"),
    (lambda sd: header(sd).update(version=3), "version 3"),
    (lambda sd: header(sd).pop("kind"), "no 'kind'"),
    (lambda sd: sd["param_groups"][0].pop("reptile"), "no header"),
    (lambda sd: header(sd).update(kind="GradientAccumulation"), "kind: it is a GradientAccumulation's"),
    (lambda sd: header(sd).pop("skipped_steps"), r"missing keys \['skipped_steps'\]"),
])
def test_a_state_dict_of_another_kind_version_or_shape_is_refused(edit, message):
    _, saved = trained()
    sd = saved.state_dict()
    edit(sd)
    _, opt = trained(steps=0)
    with pytest.raises(ValueError, match=message):
        opt.load_state_dict(sd)
    assert opt.inner_step_count == 0


# --- arguments -------------------------------------------------------------------------------


@pytest.mark.parametrize("meta_lr", [float("inf"), float("-inf")])
def test_infinite_meta_lr_is_refused(meta_lr):
    with pytest.raises(ValueError, match=f"Invalid meta_lr: {meta_lr}"):
        ReptileOptimizer(torch.optim.SGD(small_model().parameters(), lr=0.1), 2, meta_lr)


@pytest.mark.parametrize("meta_lr", [np.float32(0.5), np.float64(0.5), torch.tensor(0.5), 1, np.int64(1)])
def test_numpy_and_tensor_numbers_are_accepted(meta_lr):
    opt = ReptileOptimizer(torch.optim.SGD(small_model().parameters(), lr=0.1), np.int64(2), meta_lr)
    assert opt.meta_optimizer.param_groups[0]["lr"] == float(meta_lr)
    assert type(opt.meta_optimizer.param_groups[0]["lr"]) is float and opt.inner_steps == 2


@pytest.mark.parametrize("meta_lr, shown", [("0.5", "'0.5'"), (torch.ones(2), r"tensor\(\[1\., 1\.\]\)"),
                                            (True, "True")])
def test_other_meta_lrs_are_a_type_error_showing_the_repr(meta_lr, shown):
    with pytest.raises(TypeError, match=f"Invalid meta_lr: {shown}"):
        ReptileOptimizer(torch.optim.SGD(small_model().parameters(), lr=0.1), 2, meta_lr)


def test_an_optimizer_instance_as_meta_optimizer_suggests_a_factory():
    model = small_model()
    instance = torch.optim.Adam(model.parameters(), lr=1e-3)
    with pytest.raises(TypeError, match=r"optimizer instance \(Adam\).*functools.partial\(torch.optim.Adam"):
        ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, meta_optimizer=instance)


def test_a_factory_that_ignores_its_params_is_refused():
    model = small_model()
    with pytest.raises(ValueError, match="over the param groups it is given"):
        ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2,
                         meta_optimizer=lambda groups: torch.optim.SGD(model.parameters(), lr=0.1))


def test_meta_step_with_no_inner_step_does_not_count():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.5)
    calls = []
    opt.register_meta_step_pre_hook(lambda o: calls.append("pre"))
    opt.meta_step()
    assert opt.meta_step_count == 0 and calls == []
    train(model, opt, 2)
    opt.meta_step()
    assert opt.meta_step_count == 1 and calls == ["pre"]


def test_nesting_reptile_optimizers_is_refused():
    model = small_model()
    inner = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    with pytest.raises(TypeError, match="cannot be nested"):
        ReptileOptimizer(inner, 3)
    with pytest.raises(TypeError, match="cannot be nested"):
        ReptileOptimizer(GradientAccumulation(inner, 2), 3)


# --- hooks on the lerp path ------------------------------------------------------------------


def test_meta_optimizer_step_hooks_fire_on_the_lerp_path():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.5)
    calls = []
    opt.meta_optimizer.register_step_pre_hook(lambda o, a, k: calls.append(("pre", o, a, k)))
    opt.meta_optimizer.register_step_post_hook(lambda o, a, k: calls.append(("post", o, a, k)))
    train(model, opt, 6)
    meta = opt.meta_optimizer
    assert [(event, o, k) for event, o, _, k in calls] == [("pre", meta, {}), ("post", meta, {})] * 3
    (_, _, args, _) = calls[0]  # torch's step wrapper hands the hooks the call's arguments: none but the optimizer
    assert args == (meta,)


def test_global_optimizer_hooks_see_the_meta_step():
    from torch.optim.optimizer import register_optimizer_step_post_hook, register_optimizer_step_pre_hook

    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.5)
    seen = []
    handles = [register_optimizer_step_pre_hook(lambda o, a, k: seen.append(("pre", o))),
               register_optimizer_step_post_hook(lambda o, a, k: seen.append(("post", o)))]
    try:
        train(model, opt, 4)
    finally:
        for h in handles:
            h.remove()
    assert [e for e, o in seen if o is opt.meta_optimizer] == ["pre", "post"] * 2


def test_a_pre_hook_that_sets_the_meta_lr_is_honoured():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.5)

    def freeze(o, args, kwargs):
        o.param_groups[0]["lr"] = 0.0
    opt.meta_optimizer.register_step_pre_hook(freeze)
    start = [p.detach().clone() for p in model.parameters()]
    train(model, opt, 2)
    assert same(start, model.parameters())


def test_meta_step_hooks_are_called_with_the_optimizer_and_removable():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 1, 0.5, on_nonfinite="skip")
    calls = []
    pre = opt.register_meta_step_pre_hook(lambda o: calls.append(("pre", o.meta_step_count)))
    opt.register_meta_step_post_hook(lambda o: calls.append(("post", o.meta_step_count)))
    train(model, opt, 1)
    poisoned_step(model, opt)  # skipped: the post hook does not run
    pre.remove()
    train(model, opt, 1)
    assert calls == [("pre", 0), ("post", 1), ("pre", 1), ("post", 2)]


# --- torch.optim citizenship -----------------------------------------------------------------


def test_only_public_dynamo_apis_are_used():
    sources = Path(reptile_opt.__file__).parent.rglob("*.py")
    assert not [p.name for p in sources if "_disable_dynamo" in p.read_text()]


def test_setstate_goes_through_optimizer_setstate():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.5)
    state = opt.__getstate__()
    for key in [k for k in state if k.startswith("_optimizer_")]:
        del state[key]  # as a pickle from an older torch would lack them
    restored = ReptileOptimizer.__new__(ReptileOptimizer)
    restored.__setstate__(state)
    assert restored._optimizer_step_pre_hooks == {}
    restored.register_step_pre_hook(lambda o, a, k: None)


def test_deepcopy_and_pickle_give_working_optimizers():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 2, 0.5)
    train(model, opt, 3)
    copiers = [copy.deepcopy, lambda obj: pickle.loads(pickle.dumps(obj))]
    for copier in copiers:
        clone_model, clone = copier((model, opt))
        assert clone.param_groups is clone.inner.param_groups and clone.state is clone.inner.state
        assert clone.param_groups[0]["params"][0] is next(clone_model.parameters())
        train(clone_model, clone, 1, seed=4)
        train(model, opt, 1, seed=4)
        assert same(model.parameters(), clone_model.parameters())
        assert clone.meta_step_count == opt.meta_step_count == 2


# foreach=None was torch.optim's per-device rule (single-tensor on CPU); foreach measured faster
# for the in-place meta step on CPU too, so None is clip_grad_norm_'s rule (CPU included).
@pytest.mark.parametrize("foreach, fused_calls", [(None, 1), (True, 1), (False, 0)])
def test_foreach_none_chooses_per_device_like_torch_optim(monkeypatch, foreach, fused_calls):
    calls = []
    real = reptile_opt.lerp_sgd._multi_tensor_reptile_update
    monkeypatch.setattr(reptile_opt.lerp_sgd, "_multi_tensor_reptile_update",
                        lambda *a: calls.append(1) or real(*a))
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 1, 0.5, foreach=foreach)
    train(model, opt, 1)
    assert len(calls) == fused_calls  # on CPU too: the kernels are in place (clip_grad_norm_'s rule)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_model_cuda_after_building_moves_the_meta_weights_and_meta_state():
    model = small_model()
    adam = functools.partial(torch.optim.Adam, lr=0.01)
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, meta_optimizer=adam)
    train(model.cpu(), opt, 2)
    model.cuda()

    def train_cuda(steps):
        for s in range(steps):
            x, y = batch(s)
            opt.zero_grad()
            mse(model(x.cuda()), y.cuda()).backward()
            opt.step()
    train_cuda(2)
    assert opt.meta_step_count == 2
    for s in opt.meta_parameters():
        assert s.is_cuda and opt.meta_optimizer.state[s]["exp_avg"].is_cuda
