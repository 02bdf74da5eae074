"""The meta step's finiteness check: GradScaler's inf check at scale 1.

``found_non_finite_`` runs ``torch._amp_foreach_non_finite_check_and_unscale_`` once over tensors
that share a device and dtype, and per (device, dtype) group otherwise, with ``isfinite`` for
what that kernel does not take. The NonFiniteError / skip guarantees must hold on every path.
"""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from reptile_opt import NonFiniteError, ReptileOptimizer
from reptile_opt._tensors import common_device_and_dtype
from reptile_opt.functional import all_finite, found_non_finite_
from reptile_opt.testing import strategies as rst

from .helpers import targets_for

FLOATS = [torch.float16, torch.bfloat16, torch.float32, torch.float64]
BAD = [float("nan"), float("inf"), float("-inf")]


def bits(t):
    """The tensor's bytes, so that NaN payloads, signed zeros and subnormals compare exactly."""
    return t.detach().contiguous().view(-1).view(torch.uint8).clone()


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("bad", BAD)
def test_one_bad_element_is_found_and_no_value_changes(dtype, bad):
    tensors = [torch.randn(5, 3).to(dtype), torch.tensor([1e-40, -0.0, 3.0]).to(dtype), torch.randn(7).to(dtype)]
    before = [bits(t) for t in tensors]
    assert found_non_finite_(tensors, uniform=True).item() == 0
    tensors[2][4] = bad
    before[2] = bits(tensors[2])
    assert found_non_finite_(tensors, uniform=True).item() > 0
    assert all(torch.equal(b, bits(t)) for b, t in zip(before, tensors, strict=True))


@given(tensors=st.lists(rst.tensors(dtype=st.sampled_from(FLOATS)), min_size=1, max_size=6),
       poison=st.one_of(st.none(), st.tuples(st.integers(0, 5), st.sampled_from(BAD))))
def test_mixed_dtypes_agree_with_the_read_only_check(tensors, poison):
    if poison is not None and tensors[poison[0] % len(tensors)].numel():
        tensors[poison[0] % len(tensors)].view(-1)[0] = poison[1]
    expected = all_finite(tensors)
    assert (found_non_finite_(tensors).item() == 0) == expected
    assert (found_non_finite_(tensors, uniform=True).item() == 0) == expected  # a wrong promise too


@pytest.mark.parametrize("make", [
    lambda: torch.randn(4, dtype=torch.complex64),  # the AMP kernel has no complex form
    lambda: torch.ones(1).expand(6),  # memory overlap: the kernel cannot write it
], ids=["complex", "expanded"])
def test_tensors_the_kernel_refuses_are_checked_one_by_one(make):
    good = [torch.randn(3), make()]
    assert found_non_finite_(good, uniform=True).item() == 0
    assert found_non_finite_(good).item() == 0
    bad = make()
    bad.view(-1)[0] = float("inf") if not bad.is_complex() else complex(0, float("nan"))  # expanded: one cell
    assert found_non_finite_([torch.randn(3), bad], uniform=True).item() > 0
    assert found_non_finite_([bad, torch.randn(3)]).item() > 0


def test_an_empty_list_is_refused():
    with pytest.raises(ValueError, match="at least one tensor"):
        found_non_finite_([])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_mixed_devices_are_checked_per_device_and_summed_on_the_first():
    cpu, cuda = torch.randn(3), torch.randn(3, device="cuda", dtype=torch.bfloat16)
    found = found_non_finite_([cpu, cuda])
    assert found.device == cpu.device and found.item() == 0
    cuda[1] = float("nan")
    assert found_non_finite_([cpu, cuda], uniform=True).item() > 0  # a wrong promise: still found
    assert found_non_finite_([cuda, cpu]).device == cuda.device


# --- in ReptileOptimizer ---------------------------------------------------------------------


def mixed_params(dtypes):
    torch.manual_seed(0)
    return [torch.nn.Parameter(torch.randn(3, 2).to(dtype)) for dtype in dtypes]


def quadratic_loss(params, targets):  # |p − t|², so that complex parameters work too
    return sum(((p - t).abs() ** 2).sum().double() * (i + 1)
               for i, (p, t) in enumerate(zip(params, targets, strict=True)))


def quadratic_steps(opt, params, targets, steps, poison=None):
    for _ in range(steps):
        opt.zero_grad()
        quadratic_loss(params, targets).backward()
        if poison is not None:
            poison.grad.fill_(float("nan"))
        opt.step()


@pytest.mark.parametrize("dtypes", [FLOATS, [torch.float32, torch.complex64]], ids=["floats", "complex"])
@pytest.mark.parametrize("policy", ["raise", "skip"])
def test_mixed_dtype_models_keep_the_guarantee(dtypes, policy):
    params = mixed_params(dtypes)
    targets = [t.to(p.dtype) for p, t in zip(params, targets_for(params, seed=1), strict=True)]
    opt = ReptileOptimizer(torch.optim.SGD(params, lr=0.05), 2, 0.5, on_nonfinite=policy)
    quadratic_steps(opt, params, targets, 2)
    assert opt.meta_step_count == 1
    meta = [s.clone() for s in opt.meta_parameters()]
    quadratic_steps(opt, params, targets, 1)
    if policy == "raise":
        with pytest.raises(NonFiniteError, match="non-finite weights"):
            quadratic_steps(opt, params, targets, 1, poison=params[-1])
    else:
        quadratic_steps(opt, params, targets, 1, poison=params[-1])
        assert opt.skipped_steps == 1
    assert all(torch.equal(m, s) and torch.equal(m, p)
               for m, s, p in zip(meta, opt.meta_parameters(), params, strict=True))
    quadratic_steps(opt, params, targets, 2)  # and it goes on
    assert opt.meta_step_count == 2 and not torch.equal(meta[0], params[0])


def count_kernel_calls(monkeypatch):
    calls = []
    real = torch._amp_foreach_non_finite_check_and_unscale_
    monkeypatch.setattr(torch, "_amp_foreach_non_finite_check_and_unscale_",
                        lambda ts, found, inv: calls.append(len(ts)) or real(ts, found, inv))
    return calls


@pytest.mark.parametrize("check_finite", [True, False])
def test_one_kernel_call_per_meta_step_on_a_uniform_model(monkeypatch, check_finite):
    calls = count_kernel_calls(monkeypatch)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 1))
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 2, 0.5, check_finite=check_finite)
    for _ in range(4):
        opt.zero_grad()
        model(torch.randn(2, 3)).sum().backward()
        opt.step()
    assert calls == ([4, 4] if check_finite else [])


def test_one_kernel_call_per_dtype_when_mixed_and_the_frozen_sit_out(monkeypatch):
    calls = count_kernel_calls(monkeypatch)
    params = mixed_params([torch.float32, torch.float64, torch.float32, torch.bfloat16])
    params[3].requires_grad_(False)
    targets = [t.to(p.dtype) for p, t in zip(params, targets_for(params, seed=1), strict=True)]
    opt = ReptileOptimizer(torch.optim.SGD(params, lr=0.05), 1, 0.5)
    quadratic_steps(opt, params[:3], targets[:3], 1)
    assert sorted(calls) == [1, 2]


def test_a_model_moved_to_another_dtype_is_still_checked(monkeypatch):
    model = torch.nn.Linear(3, 1)
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), 1, 0.5)
    model.double()
    opt.zero_grad()
    model(torch.randn(2, 3, dtype=torch.float64)).sum().backward()
    model.weight.grad.fill_(float("inf"))
    with pytest.raises(NonFiniteError):
        opt.step()
    assert all(s.dtype == torch.float64 for s in opt.meta_parameters())
    assert common_device_and_dtype(list(opt.meta_parameters())) == (torch.device("cpu"), torch.float64)
