"""The meta weights mid-iteration: swap_meta_weights, and EMA/SWA through the meta-step hooks."""

import functools

import pytest
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from reptile_opt import FineGrainedTasks, ReptileOptimizer

mse = torch.nn.functional.mse_loss


def bn_model(seed=0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(3, 6), torch.nn.BatchNorm1d(6), torch.nn.Tanh(),
                               torch.nn.Linear(6, 1))


def batches(n, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(5, 3, generator=g), torch.randn(5, 1, generator=g)) for _ in range(n)]


def snapshot(model, opt):
    return ([t.detach().clone() for t in model.state_dict().values()],
            [s.detach().clone() for s in opt.meta_parameters()])


def identical(a, b):
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def train(model, opt, data, inner_steps, evaluate_at=(), evaluate=None):
    for i, (x, y) in enumerate(FineGrainedTasks(data, inner_steps=inner_steps)):
        model.train()
        opt.zero_grad()
        mse(model(x), y).backward()
        opt.step()
        if i in evaluate_at:
            with opt.swap_meta_weights():
                evaluate(model, opt)


def evaluate_meta(model, opt):
    """What a user's evaluation does: eval mode, a forward pass, back to train mode after."""
    model.eval()
    with torch.no_grad():
        model(torch.randn(4, 3))
    model.train()


@pytest.mark.parametrize("meta_optimizer", [None, functools.partial(torch.optim.Adam, lr=0.05)],
                         ids=["lerp", "adam"])
@pytest.mark.parametrize("foreach", [None, False, True])
def test_continuation_is_bit_identical(meta_optimizer, foreach):
    runs = []
    for evaluate_at in ((), (0, 1, 2, 3, 5, 6, 9)):  # mid-iteration and at its boundaries
        model = bn_model()
        opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 3,
                               meta_optimizer=meta_optimizer, foreach=foreach)
        train(model, opt, batches(4), 3, evaluate_at, evaluate_meta)
        runs.append((snapshot(model, opt), opt.state_dict()))
    (plain, plain_sd), (swapped, swapped_sd) = runs
    assert identical(plain[0], swapped[0]) and identical(plain[1], swapped[1])
    assert identical(list(plain_sd["state"][0].values()), list(swapped_sd["state"][0].values()))
    assert plain_sd["param_groups"][0]["reptile"] == swapped_sd["param_groups"][0]["reptile"]


def test_the_block_sees_the_meta_weights_and_the_explored_buffers():
    model = bn_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 4, 0.5)
    train(model, opt, batches(2), 4)
    train(model, opt, batches(1, seed=2)[:1], 2)  # two inner steps into the third iteration
    explored = [p.detach().clone() for p in model.parameters()]
    buffers = [b.detach().clone() for b in model.buffers()]
    assert not identical(explored, list(opt.meta_parameters()))
    seen = {}

    def evaluate(model, opt):
        seen["params"] = [p.detach().clone() for p in model.parameters()]
        seen["buffers"] = [b.detach().clone() for b in model.buffers()]
        evaluate_meta(model, opt)

    with opt.swap_meta_weights():
        evaluate(model, opt)
    assert identical(seen["params"], list(opt.meta_parameters()))
    assert identical(seen["buffers"], buffers)  # buffers are not meta-learned: not swapped
    assert identical(list(model.parameters()), explored)
    assert identical(list(model.buffers()), buffers)  # eval mode left the running stats alone
    assert opt.inner_step_count == 10 and opt.meta_step_count == 2


def test_an_exception_in_the_block_restores_the_explored_weights():
    model = bn_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 3, 0.5)
    data = batches(3)
    train(model, opt, data[:1], 2)  # mid-iteration
    before = snapshot(model, opt)
    with pytest.raises(KeyError, match="boom"), opt.swap_meta_weights():
        with torch.no_grad():
            for p in model.parameters():
                p.add_(1.0)  # the block may even write to the parameters
        raise KeyError("boom")
    after = snapshot(model, opt)
    assert identical(before[0], after[0]) and identical(before[1], after[1])
    # ... and training goes on as though the block had not run (its guards are gone).
    reference = bn_model()
    ref_opt = ReptileOptimizer(torch.optim.SGD(reference.parameters(), lr=0.1), 3, 0.5)
    train(reference, ref_opt, data[:1], 2)
    train(model, opt, data[1:], 3)
    train(reference, ref_opt, data[1:], 3)
    assert identical(snapshot(model, opt)[0], snapshot(reference, ref_opt)[0])


@pytest.mark.parametrize("how", ["step", "inner.step", "meta_step"])
def test_stepping_inside_the_block_is_refused(how):
    model = bn_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 3, 0.5)
    train(model, opt, batches(1), 2)
    before = snapshot(model, opt)
    with pytest.raises(RuntimeError, match="inside swap_meta_weights"), opt.swap_meta_weights():
        x, y = batches(1, seed=5)[0]
        model.eval()  # leaves the running statistics as they are
        mse(model(x), y).backward()
        {"step": opt.step, "inner.step": opt.inner.step, "meta_step": opt.meta_step}[how]()
    after = snapshot(model, opt)
    assert identical(before[0], after[0]) and identical(before[1], after[1])
    assert opt.inner_step_count == 2
    opt.zero_grad()
    train(model, opt, batches(1, seed=6), 1)  # allowed again after the block
    assert opt.meta_step_count == 1


def test_frozen_parameters_keep_their_values():
    model = bn_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 3, 0.5)
    train(model, opt, batches(1), 2)
    model[0].bias.requires_grad_(False)
    with torch.no_grad():
        model[0].bias.fill_(7.0)  # a frozen parameter the user set after the last meta step
    with opt.swap_meta_weights():
        assert torch.equal(model[0].bias, torch.full((6,), 7.0))
        assert torch.equal(model[0].weight, next(opt.meta_parameters()))
    assert torch.equal(model[0].bias, torch.full((6,), 7.0))


def test_nested_blocks_and_added_param_groups():
    model = bn_model()
    head = torch.nn.Linear(1, 1)
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 3, 0.5)
    train(model, opt, batches(1), 2)
    opt.add_param_group({"params": head.parameters()})
    explored = [p.detach().clone() for p in model.parameters()]
    with opt.swap_meta_weights(), opt.swap_meta_weights():
        assert identical(list(model.parameters()) + list(head.parameters()), list(opt.meta_parameters()))
    assert identical(list(model.parameters()), explored)


# --- EMA / SWA of the meta weights through the meta-step post hook ------------------------------


class MetaWeights(torch.nn.Module):
    """The meta weights as a module, so AveragedModel can average them."""

    def __init__(self, opt):
        super().__init__()
        self.weights = torch.nn.ParameterList(torch.nn.Parameter(s, requires_grad=False)
                                              for s in opt.meta_parameters())


def test_ema_of_the_meta_weights_updates_exactly_once_per_meta_iteration():
    model = bn_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 3, 0.5)
    ema = AveragedModel(MetaWeights(opt), multi_avg_fn=get_ema_multi_avg_fn(0.9))
    history = []

    def update(o):
        ema.update_parameters(MetaWeights(o))
        history.append([s.detach().clone() for s in o.meta_parameters()])

    opt.register_meta_step_post_hook(update)
    train(model, opt, batches(4), 3)              # 4 meta steps through step()
    train(model, opt, batches(1, seed=3)[:1], 1)  # one more inner step, then by hand:
    opt.meta_step()
    opt.meta_step()                               # no inner step since: no meta step, no update
    assert len(history) == opt.meta_step_count == 5 and ema.n_averaged.item() == 5
    expected = history[0]  # AveragedModel copies the first one, then averages
    for weights in history[1:]:
        expected = [0.9 * e + 0.1 * w for e, w in zip(expected, weights, strict=True)]
    assert all(torch.allclose(a, e, rtol=0, atol=1e-6) for a, e in zip(ema.module.weights, expected, strict=True))


def test_swa_of_the_meta_weights_is_their_mean_and_resumes():
    model = bn_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.5)
    swa = AveragedModel(MetaWeights(opt))
    seen = []
    opt.register_meta_step_post_hook(lambda o: (swa.update_parameters(MetaWeights(o)),
                                                seen.append([s.clone() for s in o.meta_parameters()])))
    data = batches(6)
    train(model, opt, data[:3], 2)
    saved = {"opt": opt.state_dict(), "swa": swa.state_dict(), "model": model.state_dict()}

    # A fresh process' worth of objects: the hook is registered again, the average reloaded.
    resumed_model = bn_model(seed=9)
    resumed_model.load_state_dict(saved["model"])
    resumed = ReptileOptimizer(torch.optim.SGD(resumed_model.parameters(), lr=0.1), 2, 0.5)
    resumed.load_state_dict(saved["opt"])
    resumed_swa = AveragedModel(MetaWeights(resumed))
    resumed_swa.load_state_dict(saved["swa"])
    resumed.register_meta_step_post_hook(lambda o: resumed_swa.update_parameters(MetaWeights(o)))
    train(model, opt, data[3:], 2)
    train(resumed_model, resumed, data[3:], 2)

    assert swa.n_averaged.item() == resumed_swa.n_averaged.item() == 6 == len(seen)
    mean = [torch.stack(ws).mean(0) for ws in zip(*seen, strict=True)]
    assert all(torch.allclose(a, m, rtol=0, atol=1e-6) for a, m in zip(swa.module.weights, mean, strict=True))
    assert identical(list(swa.parameters()), list(resumed_swa.parameters()))


def test_a_skipped_meta_iteration_does_not_update_the_average():
    model = bn_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 1, 0.5, on_nonfinite="skip")
    swa = AveragedModel(MetaWeights(opt))
    opt.register_meta_step_post_hook(lambda o: swa.update_parameters(MetaWeights(o)))
    train(model, opt, batches(1), 1)
    x, y = batches(1, seed=4)[0]
    opt.zero_grad()
    (mse(model(x), y) * float("nan")).backward()
    opt.step()
    assert opt.skipped_steps == 1 and opt.meta_step_count == 1 and swa.n_averaged.item() == 1
