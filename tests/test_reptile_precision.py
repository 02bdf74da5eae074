"""ReptileOptimizer in reduced precision: bf16 autocast, master weights, GradScaler."""

import functools

import pytest
import torch

from reptile_opt import FirstOrderMAML, ReptileOptimizer, StepOutcome

mse = torch.nn.functional.mse_loss


def small_model(seed=0, dtype=torch.float32):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1)).to(dtype)


def batch(seed, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(6, 3, generator=g).to(dtype), torch.randn(6, 1, generator=g).to(dtype)


def train(model, opt, steps, autocast=None):
    for s in range(steps):
        x, y = batch(s, next(model.parameters()).dtype)
        opt.zero_grad()
        with torch.autocast("cpu", dtype=autocast, enabled=autocast is not None):
            loss = mse(model(x).float(), y.float())
        loss.backward()
        opt.step()


def test_bf16_autocast_on_cpu_follows_the_fp32_run():
    fp32, bf16 = small_model(), small_model()
    runs = [(fp32, None), (bf16, torch.bfloat16)]
    opts = []
    for model, autocast in runs:
        opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 3, 0.5)
        train(model, opt, 12, autocast)
        opts.append(opt)
    assert opts[1].meta_step_count == 4
    assert all(s.dtype == torch.float32 for s in opts[1].meta_parameters())  # params stay fp32
    for a, b in zip(fp32.parameters(), bf16.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0.05, atol=0.02)  # bf16 matmuls: 8-bit mantissa
    assert not all(torch.equal(a, b) for a, b in zip(fp32.parameters(), bf16.parameters(), strict=True))


def nudging_run(master_weights, meta_steps=10):
    """A bf16 weight at 1.0 whose every inner step adds one bf16 spacing (2⁻⁷), β = 0.1."""
    weight = torch.nn.Parameter(torch.ones(4, dtype=torch.bfloat16))
    opt = ReptileOptimizer(torch.optim.SGD([weight], lr=2.0 ** -7), 1, 0.1, master_weights=master_weights)
    for _ in range(meta_steps):
        opt.zero_grad()
        (-weight.sum()).backward()  # gradient −1: θᴸ = θ + 2⁻⁷
        opt.step()
    return weight, next(opt.meta_parameters())


def test_without_master_weights_small_meta_steps_vanish_in_bf16():
    weight, meta = nudging_run(master_weights=False)
    assert meta.dtype == torch.bfloat16
    assert torch.equal(meta, torch.ones(4, dtype=torch.bfloat16))  # 1 + 0.1·2⁻⁷ rounds back to 1


def test_master_weights_keep_fp32_meta_weights_that_accumulate():
    weight, meta = nudging_run(master_weights=True)
    assert meta.dtype == torch.float32 and weight.dtype == torch.bfloat16
    assert torch.equal(weight, meta.to(torch.bfloat16))  # the model is the meta weights, rounded
    # Each meta step moves the fp32 meta weight by 0.1 × (bf16(meta) + 2⁻⁷ − meta).
    expected = torch.tensor(1.0)
    for _ in range(10):
        expected = expected + 0.1 * (expected.to(torch.bfloat16).float() + 2.0 ** -7 - expected)
    torch.testing.assert_close(meta, expected.expand(4), rtol=0, atol=1e-6)
    assert meta[0] > 1.005


def test_master_weights_give_the_meta_optimizer_fp32_pseudo_gradients_and_state(tmp_path):
    model = small_model(dtype=torch.bfloat16)
    adam = functools.partial(torch.optim.Adam, lr=0.01)
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 2, meta_optimizer=adam,
                           master_weights=True)
    train(model, opt, 4)
    assert all(st["exp_avg"].dtype == torch.float32 for st in opt.meta_optimizer.state.values())
    torch.save({"model": model.state_dict(), "opt": opt.state_dict()}, tmp_path / "ckpt.pt")
    train(model, opt, 3)

    clone = small_model(seed=3, dtype=torch.bfloat16)
    clone_opt = ReptileOptimizer(torch.optim.SGD(clone.parameters(), lr=0.05), 2, meta_optimizer=adam,
                                 master_weights=True)
    saved = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    clone.load_state_dict(saved["model"])
    clone_opt.load_state_dict(saved["opt"])
    train(clone, clone_opt, 3)
    assert all(torch.equal(a, b) for a, b in zip(opt.meta_parameters(), clone_opt.meta_parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), clone.parameters(), strict=True))


def test_master_weights_stay_fp32_when_the_model_is_cast_after_building():
    model = small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 2, 0.5, master_weights=True)
    plain = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 2, 0.5)
    model.bfloat16()
    train(model, opt, 2)
    train(model, plain, 2)
    assert all(s.dtype == torch.float32 for s in opt.meta_parameters())
    assert all(s.dtype == torch.bfloat16 for s in plain.meta_parameters())  # no master: they follow


def test_master_weights_leave_fp32_and_fp64_models_as_they_were():
    runs = []
    for master in (False, True):
        model = small_model(dtype=torch.float64)
        opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 2, 0.5, master_weights=master)
        train(model, opt, 6)
        runs.append(([p.detach() for p in model.parameters()], list(opt.meta_parameters())))
    assert all(torch.equal(a, b) for a, b in zip(runs[0][0], runs[1][0], strict=True))
    assert all(s.dtype == torch.float64 for s in runs[1][1])


def test_master_weights_is_checked():
    with pytest.raises(TypeError, match="Invalid master_weights: 1"):
        ReptileOptimizer(torch.optim.SGD(small_model().parameters(), lr=0.1), 2, master_weights=1)


# --- GradScaler: a skipped step is not an inner step -------------------------------------------


def scaled_run(scaler_device, model, opt, steps, overflow_at=(), autocast_dtype=None, device="cpu"):
    scaler = torch.amp.GradScaler(scaler_device, init_scale=2.0 ** 10)
    taken = []
    for s in range(steps):
        x, y = (t.to(device) for t in batch(s))
        opt.zero_grad()
        with torch.autocast(device, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            loss = mse(model(x).float(), y)
        scaler.scale(loss).backward()
        if s in overflow_at:  # what an fp16 overflow in the backward looks like
            next(model.parameters()).grad.fill_(float("inf"))
        before = opt.inner_step_count
        scaler.step(opt)  # a step the scaler found an inf in is not taken
        scaler.update()
        if opt.inner_step_count > before:
            taken.append(s)
        else:
            assert opt.last_outcome is StepOutcome.SKIPPED
    return taken, scaler


def test_a_step_gradscaler_skips_is_seen_and_keeps_firstordermaml_on_its_batch():
    """FirstOrderMAML: L support steps, then the query. A step the scaler skips is not taken and
    not counted, and says so (last_outcome SKIPPED): the loop gives that place in the task (a
    support or the query batch, in_query_step says which) a batch again."""
    model = small_model()
    opt = FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=0.05), 2,
                         meta_optimizer=functools.partial(torch.optim.SGD, lr=0.1))
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 10)
    places, s = [], 0
    while opt.meta_step_count < 3:
        place = "query" if opt.in_query_step else "support"
        x, y = batch(s)
        opt.zero_grad()
        scaler.scale(mse(model(x), y)).backward()
        if s in (1, 6):  # a support step of task 1 and the query of task 2 overflow
            next(model.parameters()).grad.fill_(float("inf"))
        scaler.step(opt)
        scaler.update()
        places.append((place, opt.last_outcome))
        s += 1
    assert places[1] == ("support", StepOutcome.SKIPPED) and places[6] == ("query", StepOutcome.SKIPPED)
    assert places[2][0] == "support" and places[7][0] == "query"  # the same place again
    assert (s, opt.skipped_steps) == (11, 0)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def plain_run(model, opt, batches):
    for s in batches:
        x, y = batch(s)
        opt.zero_grad()
        mse(model(x), y).backward()
        opt.step()


def test_a_step_gradscaler_skips_is_not_an_inner_step_on_cpu():
    model, reference = small_model(), small_model()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 3, 0.5)
    taken, scaler = scaled_run("cpu", model, opt, 8, overflow_at={1, 5})
    assert taken == [0, 2, 3, 4, 6, 7]
    assert (opt.inner_step_count, opt.meta_step_count) == (6, 2)  # meta steps after 3 *taken* steps
    assert scaler.get_scale() == 2.0 ** 8  # halved at each overflow
    assert opt.skipped_steps == 0  # the scaler's skips are not the non-finite policy's
    # Scaling by powers of two is exact: the same as a plain run over the batches taken.
    ref_opt = ReptileOptimizer(torch.optim.SGD(reference.parameters(), lr=0.05), 3, 0.5)
    plain_run(reference, ref_opt, taken)
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), reference.parameters(), strict=True))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fp16_autocast_with_gradscaler_on_cuda_skips_and_counts_only_taken_steps():
    model = small_model().cuda()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 3, 0.5)
    taken, _ = scaled_run("cuda", model, opt, 8, overflow_at={1, 5}, autocast_dtype=torch.float16,
                          device="cuda")
    assert taken == [0, 2, 3, 4, 6, 7]
    assert (opt.inner_step_count, opt.meta_step_count) == (6, 2)
    assert all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fp16_model_with_master_weights_on_cuda():
    model = small_model().cuda().half()
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.05), 2, 0.5, master_weights=True)
    for s in range(4):
        x, y = (t.cuda().half() for t in batch(s))
        opt.zero_grad()
        mse(model(x).float(), y.float()).backward()
        opt.step()
    assert all(s.dtype == torch.float32 and s.is_cuda for s in opt.meta_parameters())
    assert all(torch.equal(p, s.half()) for p, s in zip(model.parameters(), opt.meta_parameters(), strict=True))
