"""MAML's memory-bounded step: chunks of tasks adapted, backpropagated and freed one after another.

The chunked step must leave the all-at-once step's meta-gradients (and so the same outer
update), for second-order MAML and FOMAML, whatever the chunk size, one that does not divide K
included; its peak memory must stay that of one chunk as K grows.
"""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn
from torch.profiler import ProfilerActivity, profile

from reptile_opt.func import AUTO_CHUNK_BYTES, MAML

mse = nn.functional.mse_loss


def tanh_mlp(width=5, seed=0, dtype=torch.float64):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(2, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh(),
                         nn.Linear(width, 1)).to(dtype)


def tasks(k, shots, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    support = (torch.randn(k, shots, 2, generator=g, dtype=dtype), torch.randn(k, shots, 1, generator=g, dtype=dtype))
    query = (torch.randn(k, shots + 1, 2, generator=g, dtype=dtype),
             torch.randn(k, shots + 1, 1, generator=g, dtype=dtype))
    return support, query


def step_and_update(chunk_size, first_order, k, steps, seed=0):
    """Meta-gradients, returned loss and the weights after one outer SGD step, from the same start."""
    model = tanh_mlp(seed=seed)
    support, query = tasks(k, 3, seed + 1)
    maml = MAML(model, mse, inner_steps=steps, inner_lr=0.3, first_order=first_order, chunk_size=chunk_size)
    outer = torch.optim.SGD(model.parameters(), lr=0.1)
    loss = maml.step(support, query)
    grads = [p.grad.clone() for p in model.parameters()]
    outer.step()
    return grads, loss, [p.detach().clone() for p in model.parameters()]


def assert_same_step(a, b):
    for x, y in zip(a[0], b[0], strict=True):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(a[1], b[1], rtol=1e-12, atol=1e-14)
    for x, y in zip(a[2], b[2], strict=True):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("first_order", [False, True], ids=["MAML", "FOMAML"])
@pytest.mark.parametrize("chunk_size", [1, 2, 3, 5, 7], ids=lambda c: f"chunk{c}")
def test_chunked_step_equals_the_all_at_once_step(first_order, chunk_size):
    # K = 5: chunks of 2 and 3 leave a last, smaller chunk; 7 > K is one chunk.
    whole = step_and_update(None, first_order, k=5, steps=2)
    assert_same_step(step_and_update(chunk_size, first_order, k=5, steps=2), whole)


@given(k=st.integers(1, 6), chunk=st.integers(1, 6), steps=st.integers(1, 3), first_order=st.booleans(),
       seed=st.integers(0, 3))
def test_any_chunking_gives_the_same_meta_gradient(k, chunk, steps, first_order, seed):
    assert_same_step(step_and_update(chunk, first_order, k, steps, seed),
                     step_and_update(None, first_order, k, steps, seed))


def test_chunked_gradients_accumulate_onto_existing_ones_as_backward_does():
    model = tanh_mlp()
    support, query = tasks(4, 3, 0)
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    MAML(model, mse, inner_steps=2, inner_lr=0.3, chunk_size=1).step(support, query)
    fresh = tanh_mlp()
    MAML(fresh, mse, inner_steps=2, inner_lr=0.3, chunk_size=None).step(support, query)
    for p, q in zip(model.parameters(), fresh.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad + 1, rtol=1e-12, atol=1e-14)


class WithUnusedParameter(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = tanh_mlp()
        self.unused = nn.Parameter(torch.ones(3, dtype=torch.float64))  # autograd.grad needs allow_unused

    def forward(self, x):
        return self.net(x)


def test_one_task_chunks_handle_parameters_the_loss_does_not_reach():
    model = WithUnusedParameter()
    support, query = tasks(3, 3, 0)
    grads = []
    for chunk_size in (1, None):
        model.zero_grad()
        MAML(model, mse, inner_steps=2, inner_lr=0.3, chunk_size=chunk_size).step(support, query)
        assert model.unused.grad is None  # backward never reaches it, in either mode
        grads.append([p.grad.clone() for p in model.net.parameters()])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_auto_vectorises_small_models_and_goes_task_by_task_on_big_ones():
    small = MAML(tanh_mlp(), mse, inner_steps=2)
    assert small.chunk_size == "auto" and small.tasks_per_chunk(64) == 64
    big = nn.Linear(1024, 1024)  # 4 MiB of float32 weights and bias
    weights = sum(p.numel() * p.element_size() for p in big.parameters())
    assert MAML(big, mse, inner_steps=1).tasks_per_chunk(64) == AUTO_CHUNK_BYTES // (2 * weights) == 7
    assert MAML(big, mse, inner_steps=15).tasks_per_chunk(64) == 1
    assert MAML(big, mse, chunk_size=None).tasks_per_chunk(64) == 64
    assert MAML(big, mse, chunk_size=8).tasks_per_chunk(3) == 3
    auto = MAML(big, mse)
    with pytest.raises(ValueError, match="Invalid num_tasks: 0"):
        auto.tasks_per_chunk(0)


@pytest.mark.parametrize("value, error", [("half", ValueError), ("", ValueError), (1.5, TypeError)])
def test_chunk_size_is_checked(value, error):
    with pytest.raises(error, match="Invalid chunk_size"):
        MAML(tanh_mlp(), mse, chunk_size=value)


def peak_bytes(fn):
    """Peak of live bytes in torch's CPU allocator during ``fn``, above what was live before."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    live = peak = 0
    for _, nbytes in sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                            if e.name() == "[memory]"):
        live += nbytes
        peak = max(peak, live)
    return peak


@pytest.mark.parametrize("first_order", [False, True], ids=["MAML", "FOMAML"])
def test_chunked_peak_memory_does_not_grow_with_the_number_of_tasks(first_order):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(32, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, 1))

    def peak(k, chunk_size):
        g = torch.Generator().manual_seed(k)
        support = (torch.randn(k, 8, 32, generator=g), torch.randn(k, 8, 1, generator=g))
        query = (torch.randn(k, 8, 32, generator=g), torch.randn(k, 8, 1, generator=g))
        maml = MAML(model, mse, inner_steps=2, inner_lr=0.01, first_order=first_order, chunk_size=chunk_size)
        model.zero_grad(set_to_none=True)
        return peak_bytes(lambda: maml.step(support, query))

    weights = sum(p.numel() * p.element_size() for p in model.parameters())
    assert peak(16, 1) <= peak(2, 1) + weights / 8  # flat in K
    # A chunk of 4 costs what 4 tasks at once do, plus the gradient accumulated over the earlier
    # chunks, which lives beside the next chunk's until backward adds them.
    chunked = peak(16, 4)
    assert chunked <= peak(4, None) + weights * 9 / 8
    assert peak(16, None) > 3 * chunked  # all at once holds every task's graph
