"""timm's optimizer contract, kept by every ``reptile_<name>`` (reptile_opt.integrations.timm).

timm's own test suite (tests/test_optim.py in its repository; not in its wheel) checks every
registered optimizer name the same way, and these are its checks, written against our entries:
``get_optimizer_class(name, bind_defaults=False)`` is a ``torch.optim.Optimizer`` subclass;
through ``create_optimizer_v2`` with plain, per-group and single-group lrs, the optimizer prints,
lowers the loss of a small linear problem (contiguous and non-contiguous parameters), resumes
from a copy of its state_dict bit for bit, gives equal state_dicts for equal but not identical
parameters and the same representation for a repeated param group, and keeps its public
attributes under deepcopy; and it gets closer to Rosenbrock's minimum with the lr timm tunes
for it.

Every name gets the cheap checks (timm runs 200 steps per loss check, these run
``LOSS_STEPS``). Names timm's factory test leaves out are left out of them too: ``fused*``
(CUDA only), ``bnb*`` (bitsandbytes) and ``kron*`` (Kron itself does not resume bit for bit
from its state_dict; timm tests it on Rosenbrock only, as here). Rosenbrock, timm's 2000 steps
each, runs on a fixed subset, one name per optimizer family (``ROSENBROCK``): the others at
timm's lr are either barely closer after 2000 steps on their own (adamax, adan, adadelta,
adagrad, radam: 0.60 to 0.70 from an initial 0.707) or chaotic there (cadamp, adafactor), and
Reptile, like timm's ``lookahead_<name>``, which timm tests on sgd, adam(w) and radam only,
moves at about half their speed, so whether they end closer depends on the step count.
"""

import copy
import fnmatch
import functools
import pickle

import pytest
import torch
from torch.nn import Parameter

timm = pytest.importorskip("timm")

from timm.optim import OptimInfo, create_optimizer_v2, get_optimizer_class, get_optimizer_info, list_optimizers  # noqa: E402

import reptile_opt.integrations.timm as reptile_timm  # noqa: E402  (registers the names)
from reptile_opt import ReptileOptimizer  # noqa: E402

from .helpers import assert_same  # noqa: E402

NAMES = list_optimizers("reptile_*")
BUILT_HERE = [n for n in NAMES if not any(fnmatch.fnmatch(n, "reptile_" + p) for p in ("fused*", "bnb*", "kron*"))]
FIRST_ORDER = [n for n in BUILT_HERE if not get_optimizer_info(n).second_order]
LOSS_STEPS = 30  # timm: 200
ROSENBROCK_STEPS = 2000  # timm's

# timm's lrs: test_optim_factory's, by inner name (1e-2 unless listed) ...
FACTORY_LR = {**dict.fromkeys(("mars", "nadam", "claprop", "crmsproptf", "cadafactorbv", "csgdw", "csgdc", "clamb"),
                              1e-3), "cmars": 1e-4}
# ... and its per-optimizer Rosenbrock tests'.
ROSENBROCK_LR = {
    "sgd": 1e-3, "adamw": 5e-2, "adam": 5e-2, "nadam": 5e-2, "adamax": 5e-2, "nadamw": 5e-2, "adamwlegacy": 5e-2,
    "adamc": 5e-2, "kron": 1e-3, "muon": 1e-2, "nmuon": 1e-2, "adamuon": 1e-2, "nadamuon": 1e-2, "adopt": 3e-3,
    "adoptw": 3e-3, "adan": 1e-3, "adanw": 1e-3, "adabelief": 5e-2, "radam": 1e-3, "radabelief": 1e-3,
    "adadelta": 1e-1, "adagrad": 1e-1, "adafactor": 5e-2, "adafactorbv": 5e-2, "lamb": 1e-3, "lambc": 1e-3,
    "laprop": 1e-2, "lars": 1e-3, "larc": 1e-3, "nlars": 1e-3, "nlarc": 1e-3, "madgrad": 1e-2, "madgradw": 1e-2,
    "mars": 1e-3, "novograd": 1e-3, "rmsprop": 1e-2, "rmsproptf": 1e-2, "adamp": 5e-2, "sgdp": 1e-3,
    "cadamp": 5e-2, "csgdp": 5e-4, "csgdw": 5e-4,
}
# One name per family, each closer to the minimum after timm's 2000 steps alone and under Reptile.
ROSENBROCK = ["sgd", "adamw", "muon", "adopt", "adafactorbv", "kron", "lamb", "lars", "madgrad", "mars", "novograd",
              "rmsproptf", "sgdp"]


@pytest.fixture(autouse=True)
def eager_kron(monkeypatch):
    """Kron torch.compiles its helpers per parameter shape (seconds each on a CPU); eager here."""
    monkeypatch.setattr("timm.optim.kron.has_dynamo", False)


def inner_name(name):
    return name[len(reptile_timm.PREFIX):]


# timm's three param layouts, each a constructor (weight, bias) -> optimizer.
def plain(name, lr):
    return lambda weight, bias: create_optimizer_v2([weight, bias], name, lr=lr)


def per_group_lr(name, lr):
    return lambda weight, bias: create_optimizer_v2([{"params": [weight]}, {"params": [bias], "lr": lr}], name,
                                                    lr=lr / 10)


def single_group(name, lr, default_lr=True):
    if default_lr:  # timm's last case: the group's lr, the factory's own default
        return lambda weight, bias: create_optimizer_v2([{"params": bias, "lr": lr}], name)
    return lambda weight, bias: create_optimizer_v2([{"params": bias, "lr": lr}], name, lr=lr / 10)


LAYOUTS = {"plain": plain, "per_group_lr": per_group_lr,
           "single_group": functools.partial(single_group, default_lr=False), "single_group_default_lr": single_group}


def constructor(name, layout):
    return LAYOUTS[layout](name, FACTORY_LR.get(inner_name(name), 1e-2))


def linear_problem(weight, bias, input):
    """timm's closure: the loss (W x + b)² summed, gradients set."""

    def closure(optimizer):
        optimizer.zero_grad()
        loss = (weight.mv(input) + bias).pow(2).sum()
        loss.backward()
        return loss

    return closure


def test_every_entry_is_an_optimizer_class_taking_params_and_keywords():
    assert len(NAMES) == len([n for n in list_optimizers() if not n.startswith("reptile_")])
    for name in NAMES:
        cls = get_optimizer_class(name, bind_defaults=False)
        assert isinstance(cls, type) and issubclass(cls, torch.optim.Optimizer), name
        assert issubclass(cls, ReptileOptimizer) and cls.__qualname__ == name and cls.inner_name == inner_name(name)
        assert isinstance(get_optimizer_info(name), OptimInfo)
        assert cls.is_second_order == get_optimizer_info(inner_name(name)).second_order, name
        assert getattr(reptile_timm, name) is cls  # what pickle finds the class by
    sgd = get_optimizer_class("reptile_sgd", bind_defaults=False)
    opt = sgd([Parameter(torch.zeros(2))], lr=0.1, momentum=0.9, reptile_inner_steps=3, reptile_meta_lr=0.25)
    assert type(opt) is sgd and type(opt.inner) is torch.optim.SGD and opt.inner_steps == 3
    assert (opt.param_groups[0]["lr"], opt.param_groups[0]["momentum"]) == (0.1, 0.9)
    assert opt.meta_optimizer.param_groups[0]["lr"] == 0.25
    assert type(opt).__name__ == "ReptileOptimizer"  # messages and state_dict kind are ReptileOptimizer's
    with pytest.raises(TypeError, match=r"^TimmReptileOptimizer is the base of the reptile_<name> classes"):
        reptile_timm.TimmReptileOptimizer([Parameter(torch.zeros(2))], lr=0.1)


def test_create_optimizer_v2_returns_an_instance_of_the_entry_class():
    params = [Parameter(torch.zeros(2))]
    opt = create_optimizer_v2(params, "reptile_adamw", lr=0.1)
    assert type(opt) is get_optimizer_class("reptile_adamw", bind_defaults=False)
    assert not opt.is_second_order
    assert create_optimizer_v2(params, "reptile_adahessian", lr=0.1).is_second_order


def test_a_checkpoint_loads_into_a_hand_built_reptile_optimizer_and_back():
    torch.manual_seed(0)
    weight = Parameter(torch.randn(4, 3))
    twin = Parameter(weight.detach().clone())
    opt = create_optimizer_v2([weight], "reptile_adamw", lr=1e-2, reptile_inner_steps=3)
    hand_built = ReptileOptimizer(create_optimizer_v2([twin], "adamw", lr=1e-2), inner_steps=3)
    for _ in range(4):
        weight.grad = torch.ones_like(weight)
        opt.step()
    hand_built.load_state_dict(opt.state_dict())
    with torch.no_grad():
        twin.copy_(weight)
    for _ in range(5):
        weight.grad, twin.grad = torch.ones_like(weight), torch.ones_like(twin)
        opt.step()
        hand_built.step()
    assert torch.equal(weight, twin)
    opt.load_state_dict(hand_built.state_dict())


@pytest.mark.parametrize("name", FIRST_ORDER)
def test_basic_cases_lower_the_loss(name):
    """timm's _test_basic_cases_template, for each of its param layouts: prints, lowers the loss
    (contiguous and non-contiguous parameters)."""
    for layout in LAYOUTS:
        for non_contiguous in (False, True):
            torch.manual_seed(0)
            if non_contiguous:
                weight, bias = Parameter(torch.randn(10, 5, 2)[..., 0]), Parameter(torch.randn(10, 2)[..., 0])
            else:
                weight, bias = Parameter(torch.randn(10, 5)), Parameter(torch.randn(10))
            closure = linear_problem(weight, bias, torch.randn(5))
            optimizer = constructor(name, layout)(weight, bias)
            assert isinstance(optimizer, get_optimizer_class(name, bind_defaults=False))
            repr(optimizer)
            initial = closure(optimizer).item()
            for _ in range(LOSS_STEPS):
                optimizer.step(functools.partial(closure, optimizer))
            assert closure(optimizer).item() < initial, (layout, non_contiguous)


def primed(name, layout):
    """An optimizer of ``name`` over timm's linear problem in ``layout``, stepped 20 times: it, its
    constructor, (weight, bias, input) and its closure."""
    torch.manual_seed(0)
    weight, bias, input = Parameter(torch.randn(10, 5)), Parameter(torch.randn(10)), torch.randn(5)
    build = constructor(name, layout)
    optimizer = build(weight, bias)
    closure = functools.partial(linear_problem(weight, bias, input), optimizer)
    for _ in range(20):
        optimizer.step(closure)
    return optimizer, build, (weight, bias, input), closure


def primed_and_resumed(name, layout):
    """timm's _test_state_dict: an optimizer primed 20 steps, a second one on cloned parameters
    loading a deep copy of its state_dict, both stepped 20 more in lockstep, bit for bit."""
    optimizer, build, (weight, bias, input), closure = primed(name, layout)
    with torch.no_grad():
        weight_c, bias_c = Parameter(weight.clone().detach()), Parameter(bias.clone().detach())
    optimizer_c = build(weight_c, bias_c)
    closure_c = functools.partial(linear_problem(weight_c, bias_c, input), optimizer_c)
    state_dict = copy.deepcopy(optimizer.state_dict())
    optimizer_c.load_state_dict(copy.deepcopy(optimizer.state_dict()))
    for i in range(20):
        optimizer.step(closure)
        optimizer_c.step(closure_c)
        assert torch.equal(weight, weight_c) and torch.equal(bias, bias_c), (layout, i)
    return optimizer, optimizer_c, state_dict


@pytest.mark.parametrize("name", FIRST_ORDER)
def test_state_dict_resumes_bit_for_bit_and_is_deterministic(name):
    """...and the state_dict is the same for equal but not identical parameters, and deepcopy
    keeps every public attribute."""
    for layout in LAYOUTS:
        optimizer, optimizer_c, _ = primed_and_resumed(name, layout)
        assert_same(optimizer.state_dict(), optimizer_c.state_dict(), f"{layout}: state_dict")
        public = {k for k in vars(optimizer) if not k.startswith("_")}
        assert {k for k in vars(copy.deepcopy(optimizer)) if not k.startswith("_")} == public
    restored = pickle.loads(pickle.dumps(optimizer))
    assert type(restored) is type(optimizer)
    assert_same(restored.state_dict()["state"], optimizer.state_dict()["state"])


@pytest.mark.parametrize("name", FIRST_ORDER)
def test_a_repeated_param_group_has_the_same_representation(name):
    """timm's ``optimizer_c.param_groups.extend(optimizer_c.param_groups)`` on an optimizer loaded
    from a primed one's state_dict: the repeated last group is saved as the original's last group.
    (The lockstep steps between are the test above's.)"""
    for layout in LAYOUTS:
        optimizer, build, (weight, bias, _), _ = primed(name, layout)
        optimizer_c = build(Parameter(weight.detach().clone()), Parameter(bias.detach().clone()))
        optimizer_c.load_state_dict(copy.deepcopy(optimizer.state_dict()))
        optimizer_c.param_groups.extend(optimizer_c.param_groups)
        assert_same(optimizer.state_dict()["param_groups"][-1], optimizer_c.state_dict()["param_groups"][-1],
                    f"{layout}: the last group")


def drosenbrock(x, y):
    return torch.tensor((-400 * x * (y - x**2) - 2 * (1 - x), 200 * (y - x**2)))


@pytest.mark.parametrize("name", ["reptile_" + n for n in ROSENBROCK])
def test_rosenbrock_gets_closer_to_the_minimum(name):
    """timm's _test_rosenbrock: cyclic coordinate descent (only x's or only y's gradient, from a
    sparse one made dense) from (1.5, 1.5) ends no farther from (1, 1), with timm's lr for it."""
    params = Parameter(torch.tensor([1.5, 1.5]))
    optimizer = create_optimizer_v2([params], name, lr=ROSENBROCK_LR[inner_name(name)])
    solution = torch.tensor([1.0, 1.0])
    initial_dist = params.detach().dist(solution)

    def closure(w):
        optimizer.zero_grad()
        x, y = params
        loss = (1 - x) ** 2 + 100 * (y - x**2) ** 2
        loss.backward()
        grad = drosenbrock(*params.detach())
        if w:
            sparse = torch.sparse_coo_tensor(torch.tensor([[0, 0]]), torch.stack([grad[0] / 4, grad[0] - grad[0] / 4]),
                                             (2,))
        else:
            sparse = torch.sparse_coo_tensor(torch.tensor([[1, 1]]), torch.stack([grad[1] - grad[1] / 4, grad[1] / 4]),
                                             (2,))
        params.grad = sparse.to_dense()
        return loss

    for i in range(ROSENBROCK_STEPS):
        optimizer.step(functools.partial(closure, i % 2))
    assert params.detach().dist(solution) <= initial_dist
