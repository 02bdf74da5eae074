"""Property tests of the meta update's algebra (optax lookahead_test style)."""

import functools

import torch
from hypothesis import given
from hypothesis import strategies as st

from reptile_opt import FineGrainedTasks, ReptileOptimizer
from reptile_opt.functional import reptile_update
from reptile_opt.testing import strategies as rst

from .helpers import clone_params, inner_step, run_plain, targets_for

common = dict(
    params=rst.param_lists(dtype=rst.float_dtypes()),
    name=rst.inner_optimizer_names(),
    lr=rst.inner_lrs(),
    steps=rst.inner_steps(),
)


def reptile_run(params, name, lr, steps, meta_lr, iterations=1, **kwargs):
    targets = targets_for(params)
    params = clone_params(params)
    opt = ReptileOptimizer(rst.make_inner_optimizer(name, params, lr), steps,
                           None if "meta_optimizer" in kwargs else meta_lr, **kwargs)
    for _ in range(iterations * steps):
        inner_step(opt, params, targets)
    return [p.detach() for p in params], opt


@given(**common)
def test_meta_lr_zero_is_the_identity(params, name, lr, steps):
    after, opt = reptile_run(params, name, lr, steps, meta_lr=0.0)
    assert opt.meta_step_count == 1
    for a, p in zip(after, params, strict=True):
        assert torch.equal(a, p.detach())


@given(**common)
def test_meta_lr_one_lands_on_the_explored_weights(params, name, lr, steps):
    after, _ = reptile_run(params, name, lr, steps, meta_lr=1.0)
    explored, _ = run_plain(params, targets_for(params), name, lr, steps)
    for a, e in zip(after, explored, strict=True):
        assert torch.equal(a, e)


@given(params=common["params"], name=common["name"], lr=common["lr"], total=st.integers(1, 6))
def test_one_inner_step_with_meta_lr_one_is_the_inner_optimizer(params, name, lr, total):
    after, _ = reptile_run(params, name, lr, 1, meta_lr=1.0, iterations=total)
    plain, _ = run_plain(params, targets_for(params), name, lr, total)
    for a, e in zip(after, plain, strict=True):
        assert torch.equal(a, e)


@given(**common, meta_lr=rst.meta_lrs())
def test_meta_update_is_the_interpolation(params, name, lr, steps, meta_lr):
    after, _ = reptile_run(params, name, lr, steps, meta_lr)
    explored, _ = run_plain(params, targets_for(params), name, lr, steps)
    for a, e, p in zip(after, explored, params, strict=True):
        start = p.detach().double()
        expected = start + meta_lr * (e.double() - start)
        tol = 1e-5 if p.dtype == torch.float32 else 1e-12
        torch.testing.assert_close(a.double(), expected, rtol=tol, atol=tol)


class PseudoGradientSGD(torch.optim.SGD):
    """Plain SGD as the meta optimizer: not LerpSGD, so it gets θ_meta − θᴸ as .grad. It records
    the .grad of every parameter at each step, the proof that the pseudo-gradient path ran."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.seen_grads: list[list[torch.Tensor | None]] = []

    def step(self, closure=None):
        self.seen_grads.append([p.grad if p.grad is None else p.grad.clone()
                                for group in self.param_groups for p in group["params"]])
        return super().step(closure)


@given(**common, meta_lr=rst.meta_lrs())
def test_lerp_path_equals_explicit_sgd_meta_optimizer_and_reference(params, name, lr, steps, meta_lr):
    fast_path, _ = reptile_run(params, name, lr, steps, meta_lr)
    reference, _ = reptile_run(params, name, lr, steps, meta_lr, foreach=False)
    sgd = functools.partial(PseudoGradientSGD, lr=meta_lr)
    explicit, opt = reptile_run(params, name, lr, steps, meta_lr, meta_optimizer=sgd)
    explored, _ = run_plain(params, targets_for(params), name, lr, steps)
    # the pseudo-gradient path really ran: one meta step, each weight's .grad θ_meta − θᴸ
    assert len(opt.meta_optimizer.seen_grads) == 1
    for g, p, x in zip(opt.meta_optimizer.seen_grads[0], params, explored, strict=True):
        assert g is not None and torch.equal(g, p.detach() - x)
    for f, r, e in zip(fast_path, reference, explicit, strict=True):
        assert torch.equal(f, r)
        tol = 1e-6 if f.dtype == torch.float32 else 1e-14
        torch.testing.assert_close(f, e, rtol=tol, atol=tol)


@given(metas=rst.param_lists(dtype=rst.float_dtypes(low_precision=True)), meta_lr=rst.meta_lrs(),
       seed=st.integers(0, 2**32 - 1))
def test_functional_foreach_equals_single_tensor(metas, meta_lr, seed):
    generator = torch.Generator().manual_seed(seed)
    explored = [torch.randn(m.shape, generator=generator, dtype=torch.float64).to(m.dtype) for m in metas]
    single = [m.detach().clone() for m in metas]
    fused = [m.detach().clone() for m in metas]
    reptile_update(single, explored, meta_lr, foreach=False)
    reptile_update(fused, explored, meta_lr, foreach=True)
    for s, f in zip(single, fused, strict=True):
        assert torch.equal(s, f)


def lookahead_reference(w0, stream, lr, k, alpha):
    """Zhang et al. 2019, Algorithm 1, on least squares, batch size 1, written out by hand."""
    slow = w0.clone()
    fast = w0.clone()
    for t, (x, y) in enumerate(stream, start=1):
        grad = 2 * x.T @ (x @ fast - y) / x.shape[0]
        fast = fast - lr * grad
        if t % k == 0:
            slow = slow + alpha * (fast - slow)
            fast = slow.clone()
    return fast


@given(k=rst.inner_steps(), alpha=rst.meta_lrs(), lr=rst.inner_lrs(max_value=0.05),
       seed=st.integers(0, 1000))
def test_fresh_mode_with_batch_size_one_is_lookahead(k, alpha, lr, seed):
    g = torch.Generator().manual_seed(seed)
    xs = torch.randn(4 * k, 1, 3, generator=g, dtype=torch.float64)
    ys = torch.randn(4 * k, 1, 1, generator=g, dtype=torch.float64)
    w0 = torch.randn(3, 1, generator=g, dtype=torch.float64)
    stream = list(zip(xs, ys, strict=True))

    w = torch.nn.Parameter(w0.clone())
    opt = ReptileOptimizer(torch.optim.SGD([w], lr=lr), k, alpha)
    for x, y in FineGrainedTasks(stream, k, mode="fresh"):
        opt.zero_grad()
        ((x @ w - y) ** 2).mean().backward()
        opt.step()
    torch.testing.assert_close(w.detach(), lookahead_reference(w0, stream, lr, k, alpha),
                               rtol=1e-12, atol=1e-12)


@given(params=rst.param_lists(dtype=torch.float64), steps=rst.inner_steps(),
       meta_lr=st.floats(1e-3, 0.1))
def test_adam_meta_optimizer_moves_toward_the_explored_weights(params, steps, meta_lr):
    adam = functools.partial(torch.optim.Adam, lr=meta_lr)
    after, _ = reptile_run(params, "sgd", 0.05, steps, 1.0, meta_optimizer=adam)
    explored, _ = run_plain(params, targets_for(params), "sgd", 0.05, steps)
    for a, e, p in zip(after, explored, params, strict=True):
        start = p.detach()
        moved = (e - start).abs() > 1e-9
        assert torch.equal(torch.sign(a - start)[moved], torch.sign(e - start)[moved])


@given(params=rst.param_lists(), steps=rst.inner_steps(), lr=rst.inner_lrs())
def test_meta_lr_annealed_to_zero_makes_an_iteration_the_identity(params, steps, lr):
    targets = targets_for(params)
    params = clone_params(params)
    opt = ReptileOptimizer(torch.optim.SGD(params, lr=lr), steps, meta_lr=0.5)
    anneal = torch.optim.lr_scheduler.LambdaLR(opt.meta_optimizer, lambda it: 1.0 if it == 0 else 0.0)
    for _ in range(steps):
        inner_step(opt, params, targets)
    anneal.step()
    before = [p.detach().clone() for p in params]
    for _ in range(steps):
        inner_step(opt, params, targets)
    for b, p in zip(before, params, strict=True):
        assert torch.equal(b, p.detach())
