"""FirstOrderMAML: the meta step is the query gradient at the adapted weights, applied at θ⁰;
exact trajectories in degenerate settings; resume mid-iteration; argument checks."""

from __future__ import annotations

import functools

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from reptile_opt import FirstOrderMAML, ReptileOptimizer


def _linear(seed: int = 0) -> torch.nn.Linear:
    """A 3 → 1 linear layer, its weights drawn from ``seed``'s own generator (not torch's global RNG)."""
    layer = torch.nn.Linear(3, 1)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    return layer


def _loss(model, x, y):
    return ((model(x) - y) ** 2).mean()


def _meta_iteration(model, opt, support, query, inner_steps):
    for batch in [support] * inner_steps + [query]:
        opt.zero_grad()
        _loss(model, *batch).backward()
        opt.step()


def test_meta_step_is_the_query_gradient_at_the_adapted_weights():
    model = _linear()
    x, y = torch.randn(8, 3), torch.randn(8, 1)
    start = [p.detach().clone() for p in model.parameters()]
    alpha, beta, steps = 0.1, 0.5, 2
    opt = FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=alpha), steps, beta)
    _meta_iteration(model, opt, (x[:4], y[:4]), (x[4:], y[4:]), steps)

    def loss_at(ps, xs, ys):
        return ((xs @ ps[0].T + ps[1] - ys) ** 2).mean()

    adapted = [p.clone().requires_grad_() for p in start]
    for _ in range(steps):
        grads = torch.autograd.grad(loss_at(adapted, x[:4], y[:4]), adapted)
        adapted = [(p - alpha * g).detach().requires_grad_() for p, g in zip(adapted, grads, strict=True)]
    query_grads = torch.autograd.grad(loss_at(adapted, x[4:], y[4:]), adapted)
    for p, s, g in zip(model.parameters(), start, query_grads, strict=True):
        torch.testing.assert_close(p.detach(), s - beta * g)
    assert (opt.inner_step_count, opt.meta_step_count) == (steps, 1)


@given(st.integers(1, 3), st.floats(0.01, 1.0), st.integers(0, 2**16))
def test_zero_inner_lr_is_sgd_on_the_query_loss_exactly(inner_steps, beta, seed):
    """α = 0: θ' = θ⁰, so every meta step is one SGD step (lr β) on the query batch, bit for bit."""
    maml, plain = _linear(seed), _linear(seed)
    opt = FirstOrderMAML(torch.optim.SGD(maml.parameters(), lr=0.0), inner_steps, beta)
    sgd = torch.optim.SGD(plain.parameters(), lr=beta)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(3):
        support = (torch.randn(4, 3, generator=generator), torch.randn(4, 1, generator=generator))
        query = (torch.randn(4, 3, generator=generator), torch.randn(4, 1, generator=generator))
        _meta_iteration(maml, opt, support, query, inner_steps)
        sgd.zero_grad()
        _loss(plain, *query).backward()
        sgd.step()
        for a, b in zip(maml.parameters(), plain.parameters(), strict=True):
            assert torch.equal(a, b)


def test_zero_meta_lr_is_the_identity():
    model = _linear()
    start = [p.detach().clone() for p in model.parameters()]
    opt = FirstOrderMAML(torch.optim.Adam(model.parameters(), lr=0.1), 3, meta_lr=0.0)
    batch = (torch.randn(4, 3), torch.randn(4, 1))
    _meta_iteration(model, opt, batch, batch, 3)
    assert all(torch.equal(p, s) for p, s in zip(model.parameters(), start, strict=True))
    assert opt.inner.state  # Adam took its inner steps (and keeps its moments, as asked)


def test_meta_parameters_are_theta0_during_the_iteration():
    model = _linear()
    opt = FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=0.5), 2)
    start = [p.detach().clone() for p in model.parameters()]
    opt.zero_grad()
    _loss(model, torch.randn(4, 3), torch.randn(4, 1)).backward()
    opt.step()
    assert not all(torch.equal(p, s) for p, s in zip(model.parameters(), start, strict=True))
    assert all(torch.equal(m, s) for m, s in zip(opt.meta_parameters(), start, strict=True))
    assert not opt.in_query_step


def test_meta_optimizer_factory_and_inner_state_reset():
    model = _linear()
    opt = FirstOrderMAML(torch.optim.Adam(model.parameters(), lr=0.01), 1,
                         meta_optimizer=functools.partial(torch.optim.Adam, lr=1e-3), reset_inner_state=True)
    batch = (torch.randn(4, 3), torch.randn(4, 1))
    _meta_iteration(model, opt, batch, batch, 1)
    assert isinstance(opt.meta_optimizer, torch.optim.Adam) and opt.meta_optimizer.state
    assert not any(opt.inner.state.values())


def test_resume_mid_iteration_is_bit_identical():
    data = [(torch.randn(4, 3), torch.randn(4, 1)) for _ in range(7)]  # 2 iterations of L = 2, then 1 step

    def run(model, opt, batches):
        for batch in batches:
            opt.zero_grad()
            _loss(model, *batch).backward()
            opt.step()

    reference = _linear()
    ref_opt = FirstOrderMAML(torch.optim.SGD(reference.parameters(), lr=0.1, momentum=0.9), 2, 0.5)
    run(reference, ref_opt, data)

    first = _linear()
    opt = FirstOrderMAML(torch.optim.SGD(first.parameters(), lr=0.1, momentum=0.9), 2, 0.5)
    run(first, opt, data[:4])  # stop one inner step into the second meta-iteration
    state, weights = opt.state_dict(), {k: v.clone() for k, v in first.state_dict().items()}
    resumed = _linear(seed=1)
    resumed.load_state_dict(weights)
    again = FirstOrderMAML(torch.optim.SGD(resumed.parameters(), lr=0.1, momentum=0.9), 2, 0.5)
    again.load_state_dict(state)
    run(resumed, again, data[4:])
    assert all(torch.equal(a, b) for a, b in zip(reference.parameters(), resumed.parameters(), strict=True))
    assert (again.inner_step_count, again.meta_step_count) == (ref_opt.inner_step_count, ref_opt.meta_step_count)


def test_a_state_dict_of_another_kind_or_layout_is_refused_before_anything_changes():
    model = _linear()
    opt = FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=0.1), 2,
                         meta_optimizer=functools.partial(torch.optim.SGD, lr=0.2))
    inner = torch.optim.SGD(model.parameters(), lr=0.1)
    with pytest.raises(ValueError, match="not an optimizer state_dict"):  # the recipes' former {"inner", "meta"}
        opt.load_state_dict({"inner": inner.state_dict(), "meta": inner.state_dict()})
    with pytest.raises(ValueError, match="inner_steps 3, but this optimizer's is 2"):
        opt.load_state_dict(FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=0.1), 3).state_dict())
    with pytest.raises(ValueError, match="kind: it is a ReptileOptimizer's"):
        opt.load_state_dict(ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2).state_dict())
    other = torch.nn.Linear(3, 2)
    with pytest.raises(ValueError, match="param_shapes"):
        opt.load_state_dict(FirstOrderMAML(torch.optim.SGD(other.parameters(), lr=0.1), 2).state_dict())
    assert (opt.meta_step_count, opt.in_query_step) == (0, False)


@pytest.mark.parametrize("kwargs, error, message", [
    ({"inner_steps": 0}, ValueError, "Invalid inner_steps: 0"),
    ({"inner_steps": 1.5}, TypeError, "Invalid inner_steps"),
    ({"meta_lr": -1.0}, ValueError, "Invalid meta_lr: -1.0"),
    ({"meta_optimizer": "adam"}, TypeError, "is not callable"),
    ({"meta_optimizer": lambda groups: object()}, TypeError, "the factory returned object"),
    ({"meta_optimizer": lambda groups: torch.optim.SGD([torch.zeros(1, requires_grad=True)])}, ValueError,
     "param groups it is given"),
])
def test_arguments_are_checked(kwargs, error, message):
    model = _linear()
    with pytest.raises(error, match=message):
        FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=0.1), **{"inner_steps": 1, **kwargs})
    with pytest.raises(TypeError, match="Invalid inner optimizer"):
        FirstOrderMAML(model, 1)
