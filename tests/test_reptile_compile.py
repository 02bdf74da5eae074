"""ReptileOptimizer under torch.compile.

Compilation is slow on a 2-core CPU, so the models are tiny and all but one test use the
``eager`` backend (Dynamo's tracing alone: graph breaks are a tracing matter). The one
inductor test, the compiled model in the loop, costs ~30 s with a cold inductor cache on the
project's 2-core machine and ~2 s with a warm one.
"""

from collections import Counter

import pytest
import torch
from torch._dynamo.utils import counters

from reptile_opt import NonFiniteError, ReptileOptimizer
from reptile_opt.functional import found_non_finite_

from .helpers import batch
from .helpers import small_model as tiny

mse = torch.nn.functional.mse_loss


@pytest.fixture(autouse=True)
def fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def train(net, opt, steps, step=None):
    for s in range(steps):
        x, y = batch(s)
        opt.zero_grad()
        mse(net(x), y).backward()
        (step or opt.step)()


def test_a_compiled_model_in_the_loop_equals_eager():  # inductor: the slow one
    eager, source = tiny(), tiny()
    compiled = torch.compile(source)
    opts = [ReptileOptimizer(torch.optim.SGD(m.parameters(), lr=0.1), 2, 0.5) for m in (eager, source)]
    train(eager, opts[0], 6)
    train(compiled, opts[1], 6)
    assert opts[1].meta_step_count == 3
    for a, b in zip(eager.parameters(), source.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_the_finiteness_check_compiles_without_a_graph_break():
    check = torch.compile(lambda ts: found_non_finite_(ts, uniform=True), fullgraph=True, backend="eager")
    tensors = [torch.randn(3, 2), torch.randn(4)]
    assert check(tensors).item() == 0
    tensors[1][2] = float("nan")
    assert check(tensors).item() > 0


def graph_breaks(fn):
    """Run ``torch.compile(fn, backend="eager")`` once; the first lines of its graph breaks."""
    counters.clear()
    torch.compile(fn, backend="eager")()
    return Counter({reason.splitlines()[0]: n for reason, n in counters["graph_break"].items()})


BOOKKEEPING = "Skip inlining `torch.compiler.disable()`d function"  # counters and layouts, eagerly
HOST_DECISION = "Unsupported Tensor.item() call with capture_scalar_outputs=False"


@pytest.mark.parametrize("check_finite", [False, True])
def test_the_meta_step_breaks_only_for_bookkeeping_and_the_host_decision(check_finite):
    eager, source = tiny(), tiny()
    opts = [ReptileOptimizer(torch.optim.SGD(m.parameters(), lr=0.1), 10, 0.5, check_finite=check_finite)
            for m in (eager, source)]
    train(eager, opts[0], 2)
    train(source, opts[1], 2)
    opts[0].meta_step()
    breaks = graph_breaks(opts[1].meta_step)
    # The finiteness check, the lerp and the copies are traced; raising NonFiniteError (or
    # skipping) needs the check's answer on the host (a .item(), where Dynamo still traces the
    # frame that asks); nothing else breaks the graph.
    assert set(breaks) <= {BOOKKEEPING, HOST_DECISION}
    assert check_finite or HOST_DECISION not in breaks
    assert (opts[1].meta_step_count, opts[1]._steps_in_iteration) == (1, 0)  # not lost (#171590)
    assert all(torch.equal(a, b) for a, b in zip(eager.parameters(), source.parameters(), strict=True))


def test_a_compiled_step_keeps_the_results_and_the_non_finite_guarantee():
    eager, source = tiny(), tiny()
    opts = [ReptileOptimizer(torch.optim.SGD(m.parameters(), lr=0.1), 2, 0.5) for m in (eager, source)]
    compiled_step = torch.compile(opts[1].step, backend="eager")
    train(eager, opts[0], 4)
    train(source, opts[1], 4, step=compiled_step)
    assert opts[1].meta_step_count == 2
    assert all(torch.equal(a, b) for a, b in zip(eager.parameters(), source.parameters(), strict=True))

    meta = [s.clone() for s in opts[1].meta_parameters()]
    x, y = batch(9)

    def poison():
        opts[1].zero_grad()
        mse(source(x), y).backward()
        source[0].weight.grad.fill_(float("inf"))

    poison()
    compiled_step()  # the iteration's first inner step
    poison()
    with pytest.raises(NonFiniteError, match="non-finite weights"):
        compiled_step()  # its second, and the meta step
    assert all(torch.equal(m, s) and torch.equal(m, p)
               for m, s, p in zip(meta, opts[1].meta_parameters(), source.parameters(), strict=True))
