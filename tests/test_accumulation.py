"""GradientAccumulation: N equal micro-batches of a mean loss ≡ one step on their concatenation."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from reptile_opt import GradientAccumulation, StepOutcome
from reptile_opt.testing import strategies as rst


def linear(seed: int = 0) -> torch.nn.Linear:
    """A 3 → 2 float64 linear layer, its weights drawn from ``seed``'s own generator (not torch's global RNG)."""
    layer = torch.nn.Linear(3, 2).double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.5)
    return layer


@given(n=st.integers(1, 4), micro=st.integers(1, 3), name=rst.inner_optimizer_names(),
       windows=st.integers(1, 3), seed=st.integers(0, 100))
def test_accumulated_micro_batches_equal_the_large_batch(n, micro, name, windows, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(windows, n * micro, 3, generator=g, dtype=torch.float64)
    y = torch.randn(windows, n * micro, 2, generator=g, dtype=torch.float64)

    big = linear(seed)
    big_opt = rst.make_inner_optimizer(name, big.parameters(), 0.05)
    small = linear(seed)
    opt = GradientAccumulation(rst.make_inner_optimizer(name, small.parameters(), 0.05), n)
    for w in range(windows):
        big_opt.zero_grad()
        torch.nn.functional.mse_loss(big(x[w]), y[w]).backward()
        big_opt.step()
        for xm, ym in zip(x[w].chunk(n), y[w].chunk(n), strict=True):
            opt.zero_grad()
            torch.nn.functional.mse_loss(small(xm), ym).backward()
            opt.step()
    for a, b in zip(big.parameters(), small.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_resume_mid_window_keeps_the_accumulated_gradients(tmp_path):
    data = [(torch.randn(2, 3, dtype=torch.float64), torch.randn(2, 2, dtype=torch.float64))
            for _ in range(6)]

    def run(model, opt, batches):
        for xb, yb in batches:
            opt.zero_grad()
            torch.nn.functional.mse_loss(model(xb), yb).backward()
            opt.step()

    straight = linear(0)
    run(straight, GradientAccumulation(torch.optim.Adam(straight.parameters(), lr=0.1), 4), data)

    first = linear(0)
    opt = GradientAccumulation(torch.optim.Adam(first.parameters(), lr=0.1), 4)
    run(first, opt, data[:2])
    torch.save({"model": first.state_dict(), "opt": opt.state_dict()}, tmp_path / "c.pt")
    ckpt = torch.load(tmp_path / "c.pt", weights_only=True)
    second = linear(1)
    opt2 = GradientAccumulation(torch.optim.Adam(second.parameters(), lr=0.1), 4)
    second.load_state_dict(ckpt["model"])
    opt2.load_state_dict(ckpt["opt"])
    assert opt2.param_groups is opt2.inner.param_groups and opt2.state is opt2.inner.state
    run(second, opt2, data[2:])
    for a, b in zip(straight.parameters(), second.parameters(), strict=True):
        assert torch.equal(a, b)


def test_scheduler_and_invalid_arguments():
    model = linear(0)
    with pytest.raises(ValueError, match="Invalid accumulation_steps: 0"):
        GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 0)
    with pytest.raises(TypeError, match="Invalid accumulation_steps"):
        GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 2.0)
    with pytest.raises(TypeError, match="Invalid inner optimizer"):
        GradientAccumulation(model, 2)
    with pytest.raises(TypeError, match="GradientAccumulation cannot be nested"):
        GradientAccumulation(GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 2), 2)
    opt = GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    sched = torch.optim.lr_scheduler.StepLR(opt, 1, gamma=0.1)
    opt.step()
    sched.step()
    assert opt.inner.param_groups[0]["lr"] == pytest.approx(0.01)


def closure_for(model, opt, x, y):
    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(model(x), y)
        loss.backward()
        return loss
    return closure


@pytest.mark.parametrize("n", [1, 2, 3])
def test_the_closure_reaches_the_inner_optimizer_lbfgs_with_one_evaluation_is_exact(n):
    g = torch.Generator().manual_seed(n)
    x = torch.randn(2, 3 * n, 3, generator=g, dtype=torch.float64)
    y = torch.randn(2, 3 * n, 2, generator=g, dtype=torch.float64)
    big, small = linear(0), linear(0)
    big_opt = torch.optim.LBFGS(big.parameters(), lr=0.5, max_iter=1)
    opt = GradientAccumulation(torch.optim.LBFGS(small.parameters(), lr=0.5, max_iter=1), n)
    for w in range(2):
        big_opt.step(closure_for(big, big_opt, x[w], y[w]))
        for xm, ym in zip(x[w].chunk(n), y[w].chunk(n), strict=True):
            loss = opt.step(closure_for(small, opt, xm, ym))
            assert torch.isfinite(loss)
    for a, b in zip(big.parameters(), small.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_a_closure_with_sgd_equals_the_plain_loop_and_lbfgs_may_re_evaluate():
    x, y = torch.randn(4, 3, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64)
    with_closure, plain = linear(0), linear(0)
    opt = GradientAccumulation(torch.optim.SGD(with_closure.parameters(), lr=0.1), 2)
    plain_opt = GradientAccumulation(torch.optim.SGD(plain.parameters(), lr=0.1), 2)
    for xm, ym in zip(x.chunk(2), y.chunk(2), strict=True):
        opt.step(closure_for(with_closure, opt, xm, ym))
        closure_for(plain, plain_opt, xm, ym)()
        plain_opt.step()
    for a, b in zip(with_closure.parameters(), plain.parameters(), strict=True):
        assert torch.equal(a, b)

    model = linear(0)
    lbfgs = GradientAccumulation(torch.optim.LBFGS(model.parameters(), lr=0.5, max_iter=4), 2)
    for xm, ym in zip(x.chunk(2), y.chunk(2), strict=True):
        lbfgs.step(closure_for(model, lbfgs, xm, ym))
    assert lbfgs.micro_step_count == 0 and lbfgs.inner.state[next(model.parameters())]["n_iter"] == 4


def scaler_windows(count=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [[(torch.randn(4, 3, generator=g, dtype=torch.float64),
              torch.randn(4, 2, generator=g, dtype=torch.float64)) for _ in range(2)] for _ in range(count)]


def test_scaler_step_at_every_micro_batch_unscales_each_window_once():
    """The natural loop, scaler.step(opt) and scaler.update() at every micro-batch: the windows
    equal plain accumulation (scaling by powers of two is exact); the window that overflows
    is dropped uncounted and the scale halves."""
    model, reference = linear(), linear()
    opt = GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    plain = GradientAccumulation(torch.optim.SGD(reference.parameters(), lr=0.1), 2)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 8)
    outcomes = []
    for w, window in enumerate(scaler_windows()):
        for i, (x, y) in enumerate(window):
            opt.zero_grad()
            scaler.scale(torch.nn.functional.mse_loss(model(x), y)).backward()
            if w == 1 and i == 1:
                model.weight.grad.fill_(float("inf"))
            scaler.step(opt)
            scaler.update()
        outcomes.append(opt.last_outcome)
        if w != 1:
            for x, y in window:
                plain.zero_grad()
                torch.nn.functional.mse_loss(reference(x), y).backward()
                plain.step()
    assert outcomes == [StepOutcome.STEPPED, StepOutcome.SKIPPED, StepOutcome.STEPPED, StepOutcome.STEPPED]
    assert (opt.window_count, opt.skipped_steps, scaler.get_scale()) == (3, 0, 2.0 ** 7)
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), reference.parameters(), strict=True))


def test_scaler_unscale_in_the_middle_of_a_window_is_refused():
    model = linear()
    opt = GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 8)
    x, y = scaler_windows(1)[0][0]
    scaler.scale(torch.nn.functional.mse_loss(model(x), y)).backward()
    scaler.unscale_(opt)
    with pytest.raises(RuntimeError, match=r"unscale on the window's last micro-batch only"):
        scaler.step(opt)


def test_restart_window_replays_a_window_a_gradscaler_found_overflowing():
    """scaler.step(opt) on the window's last micro-batch only: a window that overflows is
    dropped uncounted, and replaying it at the halved scale equals a run without the overflow
    (scaling by powers of two is exact)."""
    model, reference = linear(), linear()
    opt = GradientAccumulation(torch.optim.SGD(model.parameters(), lr=0.1), 2)
    plain = GradientAccumulation(torch.optim.SGD(reference.parameters(), lr=0.1), 2)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 8)
    g = torch.Generator().manual_seed(0)
    windows = [[(torch.randn(4, 3, generator=g, dtype=torch.float64),
                 torch.randn(4, 2, generator=g, dtype=torch.float64)) for _ in range(2)] for _ in range(3)]
    for w, window in enumerate(windows):
        for attempt in range(2 if w == 1 else 1):  # window 1 overflows once
            for i, (x, y) in enumerate(window):
                opt.zero_grad()
                scaler.scale(torch.nn.functional.mse_loss(model(x), y)).backward()
                if i == 0:
                    opt.step()
                    continue
                if attempt == 0 and w == 1:
                    model.weight.grad.fill_(float("inf"))
                scaler.step(opt)
                scaler.update()
            if opt.last_outcome is not StepOutcome.STEPPED:
                assert opt.last_outcome is StepOutcome.SKIPPED  # dropped: the scaler found an inf
                assert opt.micro_step_count == 0 and all(p.grad is None for p in model.parameters())
        for x, y in window:
            plain.zero_grad()
            torch.nn.functional.mse_loss(reference(x), y).backward()
            plain.step()
    assert (opt.window_count, opt.skipped_steps, scaler.get_scale()) == (3, 0, 2.0 ** 7)
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), reference.parameters(), strict=True))
