"""torch's optimizer test inputs and timm's optimizer registry, through all three wrappers.

torch's own optimizer tests (``TestOptimRenewed``) run every optimizer over the configurations in
``torch.testing._internal.common_optimizers.optim_db``: tensor lr, maximize, amsgrad, nesterov,
decoupled decay, ... These tests run the same configurations (CPU, fp32 and fp64; every optimizer
there but LBFGS, which steps only through a closure that it calls many times, and SparseAdam,
which takes only sparse gradients) through ``ReptileOptimizer``, ``FirstOrderMAML`` and
``GradientAccumulation`` and check what ``TestOptimRenewed`` checks that applies to a wrapper:

* resuming from a state_dict saved mid-update (mid meta-iteration, mid window), through
  ``torch.save`` and ``torch.load(weights_only=True)``, is bit-identical to not stopping
  (wherever torch's optimizer itself resumes bit for bit; NAdam in fp64 does not);
* ``copy.deepcopy`` keeps the public attributes, and an optimizer with an LR scheduler attached
  deep-copies and pickles mid-update into one that trains its own parameters only, as the
  original goes on to;
* a step without gradients changes nothing; step pre- and post-hooks fire once per ``step()``;
* a tensor lr trains as the same float lr, and ``foreach=True`` as ``foreach=False``;

and Reptile's algebra: with β = 1 and no reset it is its inner optimizer, bit for bit; with
β = 0 the meta weights never move. Last, ``state_dict()`` only reads, over every optimizer in
timm's registry that builds on a CPU (not ``fused*``, ``bnb*``), for every wrapper, with and
without ``reset_inner_state``: a run that calls it after every step ends bit-identical to one
that never does (Kron eagerly: it torch.compiles its helpers per shape, seconds each).

The model is two 2-d weights (Muon takes matrices only), 12 numbers in all; every run is a few
steps, so each test covers all of an optimizer's configurations in one call.
"""

import copy
import functools
import io
import pickle

import pytest
import torch
from torch.nn import Parameter

pytest.importorskip("expecttest")  # torch.testing._internal imports it (the dev extra has it)

from torch.testing._internal.common_optimizers import optim_db  # noqa: E402

from reptile_opt import FirstOrderMAML, GradientAccumulation, ReptileOptimizer  # noqa: E402

from .helpers import assert_same, session_settings  # noqa: E402

session_settings()  # what importing torch.testing._internal changed, put back for the other modules

OPTIMS = [info for info in optim_db if not info.step_requires_closure and not info.only_supports_sparse_grads]
DTYPES = (torch.float32, torch.float64)
# Each wrapper mid-update after 5 steps: Reptile L = 3, FOMAML L = 2 (3 step() calls a
# meta-iteration), accumulation over 2.
WRAPPERS = {
    "reptile": lambda inner, **kw: ReptileOptimizer(inner, inner_steps=3, meta_lr=0.5, **kw),
    "fomaml": lambda inner, **kw: FirstOrderMAML(inner, inner_steps=2, meta_lr=0.1, **kw),
    "accumulation": lambda inner, **kw: GradientAccumulation(inner, accumulation_steps=2, **kw),
}
RESETS = {"reptile": (False, True), "fomaml": (False, True), "accumulation": (False,)}
PRIME, RESUME = 5, 4


def configs(info, dtype=torch.float32):
    """The optimizer's configurations in optim_db: (description, kwargs)."""
    return [(i.desc, i.kwargs) for i in info.optim_inputs_func(device="cpu", dtype=dtype)]


def make_params(dtype, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return [Parameter(torch.randn(3, 2, generator=generator, dtype=dtype)),
            Parameter(torch.randn(2, 3, generator=generator, dtype=dtype))]


def inputs(dtype, n=PRIME + RESUME + 3):
    generator = torch.Generator().manual_seed(1)
    return [torch.randn(4, 2, generator=generator, dtype=dtype) for _ in range(n)]


def groups(params):
    return [{"params": [params[0]]}, {"params": [params[1]]}]


def fresh_kwargs(kwargs):
    """The kwargs with tensors cloned: a tensor lr is the group's, written by schedulers."""
    return {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()}


def build(info, kwargs, params, wrapper=None, **wrapper_kwargs):
    inner = info.optim_cls(groups(params), **fresh_kwargs(kwargs))
    return inner if wrapper is None else WRAPPERS[wrapper](inner, **wrapper_kwargs)


def loss_of(params, x, create_graph=False):
    loss = (x @ params[0].T).tanh().matmul(params[1].T).tanh().pow(2).mean()  # bounded: maximize too
    loss.backward(create_graph=create_graph)
    return loss


def train(opt, params, xs, create_graph=False):
    for x in xs:
        opt.zero_grad()
        loss_of(params, x, create_graph)
        opt.step()


def assert_params_equal(a, b, where):
    for i, (p, q) in enumerate(zip(a, b, strict=True)):
        assert torch.equal(p, q), f"{where}: parameter {i}: {p} vs {q}"


def cases(wrappers=WRAPPERS):
    return [pytest.param(w, info, id=f"{w}-{info.name}") for w in wrappers for info in OPTIMS]


def resumed(info, kwargs, dtype, wrapper=None, **wrapper_kwargs):
    """torch's save/load test: an optimizer primed PRIME steps, its state_dict through
    ``torch.save`` and ``torch.load(weights_only=True)`` into a fresh one on cloned parameters,
    both stepped RESUME more. Returns both runs' parameters and final state_dicts."""
    xs = inputs(dtype)
    params = make_params(dtype)
    opt = build(info, kwargs, params, wrapper, **wrapper_kwargs)
    train(opt, params, xs[:PRIME])
    buffer = io.BytesIO()
    torch.save(opt.state_dict(), buffer)
    buffer.seek(0)
    params_c = [Parameter(p.detach().clone()) for p in params]
    opt_c = build(info, kwargs, params_c, wrapper, **wrapper_kwargs)
    opt_c.load_state_dict(torch.load(buffer, weights_only=True))
    train(opt, params, xs[PRIME:])
    train(opt_c, params_c, xs[PRIME:])
    return (params, opt.state_dict()), (params_c, opt_c.state_dict())


def exact(a, b):
    try:
        assert_params_equal(a[0], b[0], "")
        assert_same(a[1], b[1])
    except AssertionError:
        return False
    return True


@functools.cache
def plain_resumes_exactly(name, desc, dtype):
    """Whether torch's optimizer itself resumes bit for bit in this configuration (once per module)."""
    info = next(i for i in OPTIMS if i.name == name)
    kwargs = dict(configs(info, dtype))[desc]
    return exact(*resumed(info, kwargs, dtype))


@pytest.mark.parametrize(("wrapper", "info"), cases())
def test_resuming_from_a_weights_only_checkpoint_mid_update_is_bit_identical(wrapper, info):
    """Bit-identical wherever torch's own optimizer resumes bit for bit. Where it does not (NAdam
    in fp64: ``load_state_dict`` casts its ``mu_product`` to the parameters' dtype, so the
    resumed run computes in fp64 what the original computed in fp32), the wrapper resumes as
    close as torch's optimizer does."""
    for dtype in DTYPES:
        for desc, kwargs in configs(info, dtype):
            plain_exact = plain_resumes_exactly(info.name, desc, dtype)
            for reset in RESETS[wrapper]:
                where = f"{desc} {dtype} reset_inner_state={reset}"
                (params, state), (params_c, state_c) = resumed(info, kwargs, dtype, wrapper,
                                                               **({"reset_inner_state": True} if reset else {}))
                if plain_exact:
                    assert_params_equal(params, params_c, where)
                    assert_same(state, state_c, where)
                else:
                    for p, q in zip(params, params_c, strict=True):
                        torch.testing.assert_close(p, q, msg=lambda m, where=where: f"{where}: {m}")


@pytest.mark.parametrize("wrapper", ["reptile", "fomaml"])
def test_reset_inner_state_over_adagrad_checkpoints_at_a_boundary(wrapper):
    """Adagrad makes its state in __init__, and its __setstate__ reads it: a fresh Adagrad after a
    reset is one with that state, and a checkpoint at the boundary holds it."""
    info = next(i for i in OPTIMS if i.name == "Adagrad")
    (params, state), (params_c, state_c) = resumed(info, {}, torch.float32, wrapper, reset_inner_state=True)
    assert_params_equal(params, params_c, "Adagrad")
    assert_same(state, state_c)


@pytest.mark.parametrize(("wrapper", "info"), cases())
def test_deepcopy_and_pickle_with_a_scheduler_give_independent_optimizers(wrapper, info):
    """A copy (deepcopy, or pickle and back) of an optimizer with an LR scheduler attached trains
    its own parameters only, as the original would have; the original and its scheduler go on."""
    dtype = torch.float32
    xs = inputs(dtype)
    for desc, kwargs in configs(info, dtype):
        params = make_params(dtype)
        opt = build(info, kwargs, params, wrapper)
        train(opt, params, xs[:PRIME])
        public = {k for k in vars(opt) if not k.startswith("_")}
        assert {k for k in vars(copy.deepcopy(opt)) if not k.startswith("_")} == public, desc
        scheduler = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
        before = [p.detach().clone() for p in params]
        trained = []
        for twin in (copy.deepcopy(opt), pickle.loads(pickle.dumps(opt))):
            twin_params = [g["params"][0] for g in twin.param_groups]
            assert not any(p is q for p, q in zip(params, twin_params, strict=True)), desc
            train(twin, twin_params, xs[PRIME:])
            assert_params_equal(params, before, f"{desc}: the original after its copy stepped")
            trained.append(twin_params)
        assert_params_equal(*trained, f"{desc}: deepcopy vs pickle")
        train(opt, params, xs[PRIME:])
        assert_params_equal(params, trained[0], f"{desc}: the original vs its copy")
        lr = float(opt.param_groups[0]["lr"])
        scheduler.step()
        assert float(opt.param_groups[0]["lr"]) == lr * 0.5, desc


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copy_of_gradient_accumulation_mid_window_keeps_its_gradients(how):
    """The window's sum so far is in ``p.grad``, which a Parameter's deepcopy and pickle do not
    carry: the copy carries it itself."""
    info = next(i for i in OPTIMS if i.name == "SGD")
    xs = inputs(torch.float32)
    params = make_params(torch.float32)
    opt = build(info, {}, params, "accumulation")
    train(opt, params, xs[:1])
    twin = copy.deepcopy(opt) if how == "deepcopy" else pickle.loads(pickle.dumps(opt))
    twin_params = [g["params"][0] for g in twin.param_groups]
    train(twin, twin_params, xs[1:2])
    train(opt, params, xs[1:2])
    assert_params_equal(params, twin_params, f"{how} mid-window")


@pytest.mark.parametrize(("wrapper", "info"), cases())
def test_a_step_without_gradients_changes_nothing_and_hooks_fire_once_per_step(wrapper, info):
    dtype = torch.float32
    xs = inputs(dtype)
    for desc, kwargs in configs(info, dtype):
        params = make_params(dtype)
        opt = build(info, kwargs, params, wrapper)
        fired = {"pre": 0, "post": 0}

        def count(which, *_, fired=fired):
            fired[which] += 1

        opt.register_step_pre_hook(functools.partial(count, "pre"))
        opt.register_step_post_hook(functools.partial(count, "post"))
        before = [p.detach().clone() for p in params]
        for n in range(1, 8):  # past an update: no gradients ever
            opt.step()
            assert fired == {"pre": n, "post": n}, desc
        assert_params_equal(params, before, f"{desc}: stepped without gradients")
        train(opt, params, xs[:PRIME])
        assert fired == {"pre": 7 + PRIME, "post": 7 + PRIME}, desc


@pytest.mark.parametrize(("wrapper", "info"), cases())
def test_a_tensor_lr_trains_as_the_float_lr(wrapper, info):
    """Each configuration with a float lr (its own or the default), against the same lr as a
    tensor, where the optimizer itself takes a tensor lr there."""
    dtype = torch.float64
    xs = inputs(dtype)
    for desc, kwargs in configs(info, dtype):
        if isinstance(kwargs.get("lr"), torch.Tensor):
            continue
        lr = float(kwargs.get("lr", info.optim_cls(make_params(dtype)).defaults["lr"]))
        try:
            info.optim_cls(make_params(dtype), **{**kwargs, "lr": torch.tensor(lr, dtype=dtype)})
        except (ValueError, RuntimeError):  # the optimizer's own refusal
            continue
        runs = []
        for value in (lr, torch.tensor(lr, dtype=dtype)):
            params = make_params(dtype)
            train(build(info, {**kwargs, "lr": value}, params, wrapper), params, xs)
            runs.append(params)
        for p, q in zip(*runs, strict=True):
            torch.testing.assert_close(p, q, msg=lambda m, desc=desc: f"{desc}: {m}")


@pytest.mark.parametrize(("wrapper", "info"), cases())
def test_foreach_trains_as_the_for_loop(wrapper, info):
    if "foreach" not in info.supported_impls:
        pytest.skip(f"{info.name} has no foreach implementation")
    dtype = torch.float64
    xs = inputs(dtype)
    for desc, kwargs in configs(info, dtype):
        runs = []
        for foreach in (False, True):
            params = make_params(dtype)
            extra = {"foreach": foreach} if wrapper == "reptile" else {}  # Reptile's own meta step too
            opt = build(info, {**kwargs, "foreach": foreach}, params, wrapper, **extra)
            train(opt, params, xs)
            runs.append(params)
        for p, q in zip(*runs, strict=True):
            torch.testing.assert_close(p, q, msg=lambda m, desc=desc: f"{desc}: {m}")


@pytest.mark.parametrize("info", OPTIMS, ids=lambda info: info.name)
def test_reptile_with_beta_1_and_no_reset_is_its_inner_optimizer(info):
    for dtype in DTYPES:
        xs = inputs(dtype)
        for desc, kwargs in configs(info, dtype):
            params, plain_params = make_params(dtype), make_params(dtype)
            opt = ReptileOptimizer(build(info, kwargs, params), inner_steps=3, meta_lr=1.0)
            plain = build(info, kwargs, plain_params)
            for x in xs:
                for o, p in ((opt, params), (plain, plain_params)):
                    o.zero_grad()
                    loss_of(p, x)
                    o.step()
                assert_params_equal(params, plain_params, f"{desc} {dtype}")


@pytest.mark.parametrize("info", OPTIMS, ids=lambda info: info.name)
def test_reptile_with_beta_0_never_moves_the_meta_weights(info):
    dtype = torch.float32
    xs = inputs(dtype)
    for desc, kwargs in configs(info, dtype):
        for reset in (False, True):
            params = make_params(dtype)
            start = [p.detach().clone() for p in params]
            opt = ReptileOptimizer(build(info, kwargs, params), inner_steps=3, meta_lr=0.0, reset_inner_state=reset)
            for x in xs:
                opt.zero_grad()
                loss_of(params, x)
                opt.step()
                with opt.swap_meta_weights():
                    assert_params_equal(params, start, f"{desc} reset_inner_state={reset}: the meta weights")
            assert opt.meta_step_count == len(xs) // 3


# --- state_dict() only reads, over timm's registry ---------------------------------------------

def timm_names():
    timm_optim = pytest.importorskip("timm.optim")
    return [n for n in timm_optim.list_optimizers()
            if "reptile" not in n.split("_") and not n.startswith(("fused", "bnb"))]


try:
    TIMM_NAMES = timm_names()
except pytest.skip.Exception:
    TIMM_NAMES = []


@pytest.fixture
def eager_kron(monkeypatch):
    """Kron torch.compiles its helpers per parameter shape (seconds each on a CPU); eager here."""
    monkeypatch.setattr("timm.optim.kron.has_dynamo", False)


def timm_run(name, wrapper, reset, read_every_step, dtype=torch.float32, steps=7):
    from timm.optim import create_optimizer_v2, get_optimizer_info

    torch.manual_seed(0)
    params = make_params(dtype)
    inner = create_optimizer_v2(groups(params), name, lr=1e-2)
    opt = WRAPPERS[wrapper](inner, **({"reset_inner_state": True} if reset else {}))
    second_order = get_optimizer_info(name).second_order
    for x in inputs(dtype, steps):
        opt.zero_grad()
        loss_of(params, x, create_graph=second_order)
        opt.step()
        if read_every_step:
            opt.state_dict()
    return params, opt.state_dict()


@pytest.mark.skipif(not TIMM_NAMES, reason="timm is not installed")
@pytest.mark.parametrize("name", TIMM_NAMES)
def test_state_dict_only_reads_for_every_timm_optimizer(name, eager_kron):
    """Seven steps (two meta-iterations or windows and a part), ``state_dict()`` after each."""
    for wrapper in WRAPPERS:
        for reset in RESETS[wrapper]:
            where = f"{wrapper}({name}) reset_inner_state={reset}"
            read_params, read_state = timm_run(name, wrapper, reset, read_every_step=True)
            params, state = timm_run(name, wrapper, reset, read_every_step=False)
            assert_params_equal(read_params, params, where)
            assert_same(read_state, state, where)


@pytest.mark.skipif(not TIMM_NAMES, reason="timm is not installed")
@pytest.mark.parametrize("wrapper", ["reptile", "fomaml"])
def test_reset_inner_state_over_adahessian_trains(wrapper):
    """Adahessian builds its state (and ``p.hess`` on each parameter) in __init__ only: a fresh one
    after a reset has them, and state_dict() after every step still only reads."""
    read_params, read_state = timm_run("adahessian", wrapper, reset=True, read_every_step=True)
    params, state = timm_run("adahessian", wrapper, reset=True, read_every_step=False)
    assert_params_equal(read_params, params, f"{wrapper}(adahessian)")
    assert_same(read_state, state)
