"""The torch.func layer: functional optimizers, BatchedReptile engines, MAML and FOMAML."""

import copy
import functools

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from reptile_opt import LerpSGD, NonFiniteError, ReptileOptimizer
from reptile_opt.func import MAML, BatchedReptile, adam, per_sample_tasks, sgd, split_support_query
from reptile_opt.testing import strategies as rst

mse = nn.functional.mse_loss


def mlp(width, seed=0, dtype=torch.float32):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(2, width), nn.Tanh(), nn.Linear(width, 1)).to(dtype)


def task_batch(k, n, seed, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(k, n, 2, generator=g).to(dtype), torch.randn(k, n, 1, generator=g).to(dtype)


# --- functional optimizers -----------------------------------------------------------------

optimizer_pairs = st.sampled_from([
    (lambda: sgd(0.05), functools.partial(torch.optim.SGD, lr=0.05)),
    (lambda: sgd(0.05, momentum=0.9), functools.partial(torch.optim.SGD, lr=0.05, momentum=0.9)),
    (lambda: sgd(0.05, momentum=0.9, nesterov=True, weight_decay=0.1),
     functools.partial(torch.optim.SGD, lr=0.05, momentum=0.9, nesterov=True, weight_decay=0.1)),
    (lambda: adam(0.01), functools.partial(torch.optim.Adam, lr=0.01)),
    (lambda: adam(0.01, weight_decay=0.1), functools.partial(torch.optim.Adam, lr=0.01, weight_decay=0.1)),
    (lambda: adam(0.01, weight_decay=0.1, decoupled_weight_decay=True),
     functools.partial(torch.optim.AdamW, lr=0.01, weight_decay=0.1)),
])


@given(params=rst.param_lists(dtype=torch.float64), pair=optimizer_pairs, steps=st.integers(1, 6),
       seed=st.integers(0, 2**32 - 1))
def test_functional_optimizers_follow_torch_optim(params, pair, steps, seed):
    make_functional, make_torch = pair
    generator = torch.Generator().manual_seed(seed)
    targets = [torch.randn(p.shape, dtype=p.dtype, generator=generator) for p in params]
    torch_params = [nn.Parameter(p.detach().clone()) for p in params]
    torch_opt = make_torch(torch_params)
    opt = make_functional()
    fparams = {str(i): p.detach().clone() for i, p in enumerate(params)}
    state = opt.init(fparams)
    for _ in range(steps):
        torch_opt.zero_grad()
        sum(((p - t) ** 2 * (1 + p.abs())).sum() for p, t in zip(torch_params, targets, strict=True)).backward()
        torch_opt.step()
        grads = {str(i): 2 * (p - t) * (1 + p.abs()) + ((p - t) ** 2) * torch.sign(p)
                 for i, (p, t) in enumerate(zip(fparams.values(), targets, strict=True))}
        fparams, state = opt.update(grads, state, fparams)
    for i, p in enumerate(torch_params):
        torch.testing.assert_close(fparams[str(i)], p.detach(), rtol=1e-6, atol=1e-6)


def test_functional_optimizer_arguments_are_checked():
    with pytest.raises(ValueError, match="Invalid learning rate: -1"):
        sgd(-1)
    with pytest.raises(ValueError, match="Invalid beta parameter at index 1: 1.0"):
        adam(betas=(0.9, 1.0))


# --- BatchedReptile ------------------------------------------------------------------------


@given(width=st.integers(1, 6), k=st.integers(1, 5), n=st.integers(1, 4), steps=st.integers(1, 3),
       meta_lr=rst.meta_lrs(), seed=st.integers(0, 1000), use_adam=st.booleans())
def test_vmap_and_serial_engines_agree(width, k, n, steps, meta_lr, seed, use_adam):
    batch = task_batch(k, n, seed)
    results = []
    for engine in ("vmap", "serial"):
        model = mlp(width, seed)
        inner = adam(0.01) if use_adam else sgd(0.05, momentum=0.5)
        br = BatchedReptile(model, mse, steps, inner, meta_lr, engine=engine)
        br.step(batch)
        results.append([p.detach() for p in model.parameters()])
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@given(k=st.integers(1, 4), steps=st.integers(1, 3), meta_lr=rst.meta_lrs(), seed=st.integers(0, 100))
def test_meta_update_is_the_interpolation_toward_the_mean_trajectory(k, steps, meta_lr, seed):
    x, y = task_batch(k, 3, seed, torch.float64)
    finals = []
    for task in range(k):  # each task's trajectory with torch.optim
        model = mlp(3, seed, torch.float64)
        opt = torch.optim.SGD(model.parameters(), lr=0.1)
        for _ in range(steps):
            opt.zero_grad()
            mse(model(x[task]), y[task]).backward()
            opt.step()
        finals.append([p.detach() for p in model.parameters()])
    model = mlp(3, seed, torch.float64)
    start = [p.detach().clone() for p in model.parameters()]
    BatchedReptile(model, mse, steps, sgd(0.1), meta_lr, chunk_size=2).step((x, y))
    for i, (s, p) in enumerate(zip(start, model.parameters(), strict=True)):
        mean = torch.stack([f[i] for f in finals]).mean(0)
        torch.testing.assert_close(p.detach(), s + meta_lr * (mean - s), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("engine", ["vmap", "serial"])
def test_chunks_give_the_same_meta_step(engine):
    batch = task_batch(5, 3, 0, torch.float64)
    results = []
    for chunk in (None, 2, 5, 9):
        model = mlp(3, dtype=torch.float64)
        loss = BatchedReptile(model, mse, 2, sgd(0.1), 0.7, engine=engine, chunk_size=chunk).step(batch)
        results.append(([p.detach() for p in model.parameters()], loss))
    for params, loss in results[1:]:
        torch.testing.assert_close(loss, results[0][1], rtol=1e-12, atol=1e-12)
        for a, b in zip(params, results[0][0], strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_one_task_equals_reptile_optimizer():
    x, y = task_batch(1, 4, 0)
    model = mlp(4)
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=0.01), 3, 0.5, reset_inner_state=True)
    for _ in range(3):
        opt.zero_grad()
        mse(model(x[0]), y[0]).backward()
        opt.step()
    other = mlp(4)
    BatchedReptile(other, mse, 3, adam(0.01), 0.5).step((x, y))
    for a, b in zip(model.parameters(), other.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


def test_training_batchnorm_gets_a_clear_error_and_eval_batchnorm_works():
    model = nn.Sequential(nn.Linear(2, 3), nn.BatchNorm1d(3), nn.Linear(3, 1))
    br = BatchedReptile(model, mse, 2)
    with pytest.raises(ValueError, match="BatchNorm layer '1' is in training mode.*GroupNorm"):
        br.step(task_batch(2, 4, 0))
    model[1].eval()
    br.step(task_batch(2, 4, 0))


def test_dropout_randomness_is_configurable():
    model = nn.Sequential(nn.Linear(2, 8), nn.Dropout(0.5), nn.Linear(8, 1))
    with pytest.raises(RuntimeError, match="randomness"):
        BatchedReptile(model, mse, 1).step(task_batch(2, 3, 0))
    BatchedReptile(model, mse, 1, randomness="different").step(task_batch(2, 3, 0))


@pytest.mark.parametrize("engine", ["vmap", "serial"])
def test_state_round_trip_resumes_bit_exactly(tmp_path, engine):
    batches = [task_batch(3, 2, s) for s in range(4)]
    factory = functools.partial(torch.optim.Adam, lr=0.01)

    def make(seed=0):
        model = mlp(3, seed)
        return model, BatchedReptile(model, mse, 2, sgd(0.1), meta_optimizer=factory, engine=engine)

    straight, br = make()
    for b in batches:
        br.step(b)
    first, br1 = make()
    for b in batches[:2]:
        br1.step(b)
    torch.save({"model": first.state_dict(), "br": br1.state_dict()}, tmp_path / "c.pt")
    ckpt = torch.load(tmp_path / "c.pt", weights_only=True)
    second, br2 = make(seed=9)
    second.load_state_dict(ckpt["model"])
    br2.load_state_dict(ckpt["br"])
    for b in batches[2:]:
        br2.step(b)
    assert br2.meta_step_count == 4
    for a, b in zip(straight.parameters(), second.parameters(), strict=True):
        assert torch.equal(a, b)


def test_batched_reptile_arguments_are_checked():
    model = mlp(2)
    with pytest.raises(ValueError, match="Invalid engine: 'loop'"):
        BatchedReptile(model, mse, 1, engine="loop")
    with pytest.raises(ValueError, match="Invalid inner_steps: 0"):
        BatchedReptile(model, mse, 0)
    with pytest.raises(ValueError, match="Invalid meta_lr: -1"):
        BatchedReptile(model, mse, 1, meta_lr=-1)
    with pytest.raises(TypeError, match="Invalid inner_optimizer"):
        BatchedReptile(model, mse, 1, torch.optim.SGD(model.parameters(), lr=0.1))


def test_batched_reptile_checks_its_meta_optimizer_as_reptile_optimizer_does():
    model = mlp(2)
    with pytest.raises(TypeError, match=r"optimizer instance \(Adam\).*functools.partial"):
        BatchedReptile(model, mse, 1, meta_optimizer=torch.optim.Adam(model.parameters()))
    with pytest.raises(TypeError, match="the factory returned list"):
        BatchedReptile(model, mse, 1, meta_optimizer=lambda groups: [])
    with pytest.raises(ValueError, match="over the param groups it is given"):
        BatchedReptile(model, mse, 1, meta_optimizer=lambda groups: torch.optim.SGD(model[0].parameters(), lr=0.1))
    assert isinstance(BatchedReptile(model, mse, 1).meta_optimizer, LerpSGD)  # the lerp, as before


# --- MAML ----------------------------------------------------------------------------------


def test_second_order_maml_passes_gradcheck_through_two_inner_steps():
    model = mlp(3, dtype=torch.float64)
    maml = MAML(model, mse, inner_steps=2, inner_lr=0.1)
    support, query = split_support_query(*task_batch(2, 6, 0, torch.float64))
    names = [n for n, _ in model.named_parameters()]

    def meta_loss(*tensors):
        return maml.meta_loss(dict(zip(names, tensors, strict=True)), support, query)

    inputs = tuple(p.detach().clone().requires_grad_() for p in model.parameters())
    assert torch.autograd.gradcheck(meta_loss, inputs, eps=1e-6, atol=1e-5)


def reference_maml_grads(model, support, query, steps, lr, first_order):
    """MAML written with torch.autograd.grad, one task at a time."""
    params = list(model.parameters())
    total = [torch.zeros_like(p) for p in params]
    k = support[0].shape[0]
    names = [n for n, _ in model.named_parameters()]

    def loss_at(weights, x, y):
        return mse(torch.func.functional_call(model, dict(zip(names, weights, strict=True)), (x,)), y)

    for t in range(k):
        fast = params
        for _ in range(steps):
            grads = torch.autograd.grad(loss_at(fast, support[0][t], support[1][t]), fast,
                                        create_graph=not first_order)
            fast = [p - lr * g for p, g in zip(fast, grads, strict=True)]
        query_loss = loss_at(fast, query[0][t], query[1][t])
        for acc, g in zip(total, torch.autograd.grad(query_loss, params), strict=True):
            acc += g / k
    return total


@pytest.mark.parametrize("first_order", [False, True])
def test_maml_matches_an_autograd_reference(first_order):
    support, query = split_support_query(*task_batch(3, 6, 1, torch.float64))
    model = mlp(4, dtype=torch.float64)
    expected = reference_maml_grads(model, support, query, 2, 0.1, first_order)
    MAML(model, mse, inner_steps=2, inner_lr=0.1, first_order=first_order).step(support, query)
    for p, e in zip(model.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, e, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("first_order", [False, True])
def test_maml_on_linear_regression_equals_the_closed_form(first_order):
    g = torch.Generator().manual_seed(3)
    xs, xq = torch.randn(1, 5, 3, generator=g, dtype=torch.float64), torch.randn(1, 4, 3, generator=g,
                                                                                    dtype=torch.float64)
    ys, yq = torch.randn(1, 5, 1, generator=g, dtype=torch.float64), torch.randn(1, 4, 1, generator=g,
                                                                                    dtype=torch.float64)
    model = nn.Linear(3, 1, bias=False).double()
    w = model.weight.detach().T.clone()  # [3, 1]
    alpha = 0.05
    n_s, n_q = xs.shape[1], xq.shape[1]  # mse averages over the samples
    hessian = 2 * xs[0].T @ xs[0] / n_s
    adapted = w - alpha * 2 * xs[0].T @ (xs[0] @ w - ys[0]) / n_s
    query_grad = 2 * xq[0].T @ (xq[0] @ adapted - yq[0]) / n_q
    identity = torch.eye(3, dtype=torch.float64)
    expected = query_grad if first_order else (identity - alpha * hessian) @ query_grad
    MAML(model, mse, inner_steps=1, inner_lr=alpha, first_order=first_order).step((xs, ys), (xq, yq))
    torch.testing.assert_close(model.weight.grad.T, expected, rtol=1e-12, atol=1e-12)


def test_adapt_returns_the_fine_tuned_parameters():
    model = mlp(3, dtype=torch.float64)
    x, y = task_batch(1, 5, 2, torch.float64)
    adapted = MAML(model, mse, inner_steps=1, inner_lr=0.1).adapt((x[0], y[0]), steps=3)
    copy = mlp(3, dtype=torch.float64)
    opt = torch.optim.SGD(copy.parameters(), lr=0.1)
    for _ in range(3):
        opt.zero_grad()
        mse(copy(x[0]), y[0]).backward()
        opt.step()
    for (name, p) in copy.named_parameters():
        torch.testing.assert_close(adapted[name].detach(), p.detach(), rtol=1e-12, atol=1e-12)


# --- task helpers --------------------------------------------------------------------------


def test_task_helpers():
    x, y = torch.arange(12.0).view(6, 2), torch.arange(6.0).view(6, 1)
    xt, yt = per_sample_tasks(x, y)
    assert xt.shape == (6, 1, 2) and yt.shape == (6, 1, 1)
    (xs, ys), (xq, yq) = split_support_query(x.view(3, 2, 2), y.view(3, 2, 1))
    assert xs.shape == (3, 1, 2) and torch.equal(xq[:, 0], x.view(3, 2, 2)[:, 1])
    (fs,), (fq,) = split_support_query(x, dim=0)
    assert torch.equal(torch.cat([fs, fq]), x)
    with pytest.raises(ValueError, match="Invalid support size: 2"):
        split_support_query(x.view(3, 2, 2), support=2)


# --- bad input and non-finite values ----------------------------------------------------


@pytest.mark.parametrize("engine", ["vmap", "serial"])
@pytest.mark.parametrize("poison", ["input", "weight"])
def test_batched_reptile_non_finite_raises_with_the_model_untouched(engine, poison):

    model = mlp(3)
    factory = functools.partial(torch.optim.Adam, lr=0.01)
    br = BatchedReptile(model, mse, 2, sgd(0.1), meta_optimizer=factory, engine=engine)
    x, y = task_batch(3, 2, 0)
    if poison == "input":
        x[1, 0, 0] = float("nan")
    else:
        with torch.no_grad():
            model[0].weight[0, 0] = float("inf")
    before = [p.detach().clone() for p in model.parameters()]
    with pytest.raises(NonFiniteError, match="BatchedReptile: a non-finite inner loss or trajectory"):
        br.step((x, y))
    for b, p in zip(before, model.parameters(), strict=True):
        assert torch.equal(b, p.detach())
    assert br.meta_step_count == 0 and not br.meta_optimizer.state


def learners(model, loss_fn=mse, **kwargs):
    return [lambda: BatchedReptile(model, loss_fn, 1, **kwargs), lambda: MAML(model, loss_fn, **kwargs)]


@pytest.mark.parametrize("which", [0, 1], ids=["BatchedReptile", "MAML"])
@pytest.mark.parametrize(
    "build, error, message",
    [
        (lambda: learners(mlp(2), loss_fn="mse"), TypeError, "Invalid loss_fn: 'mse' is not callable"),
        (lambda: learners(mlp(2).requires_grad_(False)), ValueError, "has none with requires_grad=True"),
        (lambda: learners(nn.ReLU()), ValueError, "needs trainable parameters"),
        (lambda: learners(mlp(2), chunk_size=True), TypeError, "Invalid chunk_size: True"),
        (lambda: learners(mlp(2), chunk_size=2.0), TypeError, "Invalid chunk_size: 2.0"),
        (lambda: learners(mlp(2), chunk_size=0), ValueError, "Invalid chunk_size: 0"),
    ],
)
def test_construction_refuses_bad_arguments(which, build, error, message):
    with pytest.raises(error, match=message):
        build()[which]()


def test_maml_first_order_must_be_a_bool():
    with pytest.raises(TypeError, match="Invalid first_order: 'yes'"):
        MAML(mlp(2), mse, first_order="yes")


def bad_batches():
    x, y = task_batch(3, 4, 0)
    return [
        ((x[:0], y[:0]), ValueError, "holds no tasks"),
        ((x, y[:, :3]), ValueError, "disagree on the number of samples: 4 != 3"),
        ((x, y[:2]), ValueError, "disagree on the number of tasks: 3 != 2"),
        ((x, y[..., 0]), ValueError, r"predictions of shape \(4, 1\) and targets of shape \(4,\) would broadcast"),
        ((x[:, :0], y[:, :0]), ValueError, "holds no samples"),
        ((x[0, 0], y[0, 0]), ValueError, "need dimensions"),
        ([x], TypeError, "expected a pair of tensors"),
    ]


@pytest.mark.parametrize("case", range(len(bad_batches())))
@pytest.mark.parametrize("engine", ["vmap", "serial"])
def test_batched_reptile_refuses_bad_batches_before_touching_the_model(case, engine):
    batch, error, message = bad_batches()[case]
    model = mlp(3)
    before = [p.detach().clone() for p in model.parameters()]
    with pytest.raises(error, match=message):
        BatchedReptile(model, mse, 1, engine=engine).step(batch)
    assert all(torch.equal(b, p) for b, p in zip(before, model.parameters(), strict=True))


@pytest.mark.parametrize("case", range(len(bad_batches())))
def test_maml_refuses_bad_support_and_query(case):
    batch, error, message = bad_batches()[case]
    good = task_batch(3, 4, 1)
    model = mlp(3)
    for support, query in [(batch, good), (good, batch)]:
        with pytest.raises(error, match=message):
            MAML(model, mse).step(support, query)
    assert all(p.grad is None for p in model.parameters())


def test_maml_adapt_checks_its_support_and_class_index_targets_pass():
    model = mlp(3)
    x, y = task_batch(1, 4, 0)
    with pytest.raises(ValueError, match="disagree on the number of samples: 4 != 3"):
        MAML(model, mse).adapt((x[0], y[0, :3]))
    classifier = nn.Linear(2, 3)
    xs, xq = torch.randn(2, 4, 2), torch.randn(2, 4, 2)
    ys, yq = torch.randint(0, 3, (2, 4)), torch.randint(0, 3, (2, 4))
    loss = MAML(classifier, nn.functional.cross_entropy).step((xs, ys), (xq, yq))
    assert torch.isfinite(loss)


# --- BatchedReptile(compile=...) ---------------------------------------------------------
#
# The aot_eager backend (Dynamo's tracing and AOTAutograd, no code generation) keeps these
# fast on 2 cores; benchmarks/bench_func.py checks the default inductor backend against the
# deep-copy loop at every K it times.


@pytest.mark.parametrize("engine", ["vmap", "serial"])
def test_compiled_exploration_equals_eager(engine):
    torch._dynamo.reset()
    runs = [BatchedReptile(mlp(6), mse, 3, sgd(0.05), 0.5, engine=engine, compile=c)
            for c in (False, {"backend": "aot_eager"})]
    for seed in range(2):
        for run in runs:
            run.step(task_batch(4, 5, seed))
    for a, b in zip(runs[0].model.parameters(), runs[1].model.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def compiles_for(shapes, options):
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    run = BatchedReptile(mlp(6), mse, 2, sgd(0.05), 0.5, compile={"backend": "eager", **options})
    graphs = []
    for seed, (k, n) in enumerate(shapes):
        run.step(task_batch(k, n, seed))
        graphs.append(counters["stats"]["unique_graphs"])
    return graphs


def test_a_new_task_or_shot_count_recompiles_once_then_is_dynamic():
    # torch.compile's automatic dynamic shapes: the second K recompiles with K symbolic, so a
    # third K reuses it; the shot count likewise. dynamic=True compiles once for all. (Sizes
    # apart from the model's 2 inputs and 6 hidden units: "duck sizing" would tie them.)
    shapes = [(4, 3), (5, 3), (7, 3), (7, 4)]
    assert compiles_for(shapes, {}) == [1, 2, 2, 3]
    assert compiles_for(shapes, {"dynamic": True}) == [1, 1, 1, 1]


def test_compiled_exploration_keeps_the_non_finite_guarantee():
    torch._dynamo.reset()
    br = BatchedReptile(mlp(6), mse, 2, sgd(0.05), 0.5, compile={"backend": "aot_eager"})
    before = [p.detach().clone() for p in br.model.parameters()]
    x, y = task_batch(3, 4, 0)
    y[1, 0] = float("nan")
    with pytest.raises(NonFiniteError):
        br.step((x, y))
    assert all(torch.equal(a, b) for a, b in zip(before, br.model.parameters(), strict=True))


@pytest.mark.parametrize("value, error, message", [
    ("yes", TypeError, "Invalid compile: 'yes'"),
    ({"fullgraf": True}, ValueError, r"unknown torch.compile options \['fullgraf'\]"),
])
def test_compile_is_checked(value, error, message):
    with pytest.raises(error, match=message):
        BatchedReptile(mlp(4), mse, 2, compile=value)


# --- BatchedReptile on low-precision weights, and parameters frozen after construction ----------


@pytest.mark.parametrize("engine", ["vmap", "serial"])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_weights_with_inner_lr_zero_stay_bit_identical(engine, dtype):
    model = mlp(16, seed=3, dtype=dtype)
    before = [p.detach().clone() for p in model.parameters()]
    BatchedReptile(model, mse, 2, sgd(0.0), meta_lr=1.0, engine=engine).step(task_batch(13, 4, 0, dtype))
    assert all(torch.equal(p, b) for p, b in zip(model.parameters(), before, strict=True))


@pytest.mark.parametrize("chunk_size", [None, 4])
def test_bf16_beta_one_lands_on_the_mean_trajectory_rounded_once(chunk_size):
    model = mlp(16, seed=4, dtype=torch.bfloat16)
    br = BatchedReptile(model, mse, 2, sgd(0.1), meta_lr=1.0, chunk_size=chunk_size)
    batch = task_batch(11, 4, 1, torch.bfloat16)
    explored, _ = br.explore(batch)
    expected = {n: t.double().mean(dim=0).to(torch.bfloat16) for n, t in explored.items()}
    br.step(batch)
    for name, p in model.named_parameters():
        assert torch.equal(p, expected[name]), name


def frozen_after_construction(meta_optimizer=None):
    model = mlp(4, seed=5)
    br = BatchedReptile(model, mse, 2, sgd(0.1), meta_lr=0.5, meta_optimizer=meta_optimizer)
    model[0].weight.requires_grad_(False)
    return model, br


@pytest.mark.parametrize("meta_optimizer", [None, functools.partial(torch.optim.Adam, lr=0.01)])
def test_a_parameter_frozen_after_construction_sits_out(meta_optimizer):
    model, br = frozen_after_construction(meta_optimizer)
    frozen = model[0].weight.detach().clone()
    others = [p.detach().clone() for p in model.parameters() if p.requires_grad]
    br.step(task_batch(3, 4, 2))
    assert torch.equal(model[0].weight, frozen)
    trained = [p for p in model.parameters() if p.requires_grad]
    assert all(not torch.equal(p, b) for p, b in zip(trained, others, strict=True))


def test_a_frozen_parameter_is_held_fixed_in_the_inner_trajectories():
    model, br = frozen_after_construction()
    reference = mlp(4, seed=5)
    for p, q in zip(reference.parameters(), model.parameters(), strict=True):
        p.requires_grad_(q.requires_grad)
    ref = BatchedReptile(reference, mse, 2, sgd(0.1), meta_lr=0.5)  # built with the parameter frozen
    batch = task_batch(3, 4, 3)
    br.step(batch)
    ref.step(batch)
    for a, b in zip(model.parameters(), reference.parameters(), strict=True):
        assert torch.equal(a, b)


def test_a_parameter_unfrozen_after_construction_is_trained():
    model = mlp(4, seed=6)
    model[2].bias.requires_grad_(False)
    br = BatchedReptile(model, mse, 2, sgd(0.1), meta_lr=0.5)
    model[2].bias.requires_grad_(True)
    bias = model[2].bias.detach().clone()
    br.step(task_batch(3, 4, 4))
    assert not torch.equal(model[2].bias, bias)


def test_a_step_with_every_parameter_frozen_is_refused_with_the_model_untouched():
    model = mlp(4, seed=7)
    br = BatchedReptile(model, mse, 2, sgd(0.1))
    model.requires_grad_(False)
    with pytest.raises(ValueError, match="BatchedReptile needs trainable parameters"):
        br.step(task_batch(3, 4, 5))
    assert br.meta_step_count == 0


def test_state_saved_before_a_freeze_loads_and_resumes_bit_exactly():
    factory = functools.partial(torch.optim.Adam, lr=0.01)
    batches = [task_batch(3, 4, s) for s in range(4)]

    def make(seed=0, frozen=False):
        model = mlp(4, seed)
        model[0].bias.requires_grad_(not frozen)
        return model, BatchedReptile(model, mse, 2, sgd(0.1), meta_optimizer=factory)

    straight, br = make()
    saved = None
    for i, b in enumerate(batches):
        if i == 2:
            saved = (copy.deepcopy(straight.state_dict()), copy.deepcopy(br.state_dict()))
            straight[0].bias.requires_grad_(False)
        br.step(b)
    resumed, br2 = make(seed=9, frozen=True)  # built over a model with the parameter already frozen
    resumed.load_state_dict(saved[0])
    br2.load_state_dict(saved[1])
    for b in batches[2:]:
        br2.step(b)
    for a, b in zip(straight.parameters(), resumed.parameters(), strict=True):
        assert torch.equal(a, b)
