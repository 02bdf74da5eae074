"""``reptile_<inner>`` names in timm's optimizer factory (reptile_opt.integrations.timm).

Each name must build a ReptileOptimizer over exactly what timm builds for ``<inner>`` with the
same arguments (param groups, hyperparameters, defaults), train bit for bit as the hand-built
wrapper, take Reptile's own ``reptile_`` keywords, and fail where timm fails.
"""

import ast
import copy
import inspect
import json
import logging
from pathlib import Path

import pytest
import torch

timm = pytest.importorskip("timm")

from timm.optim import (  # noqa: E402
    Lookahead,
    OptimInfo,
    OptimizerRegistry,
    create_optimizer_v2,
    get_optimizer_class,
    get_optimizer_info,
    list_optimizers,
)
from timm.optim._optim_factory import default_registry  # noqa: E402

import reptile_opt.integrations.timm as reptile_timm  # noqa: E402  (registers the names)
from reptile_opt import ReptileOptimizer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HYPER = dict(lr=1e-2, weight_decay=0.05)


def make_model(seed=0):
    torch.manual_seed(seed)
    return timm.create_model("test_resnet", pretrained=False, num_classes=3)


def groups(opt):
    """Each param group as (its parameters, by identity and in order; its other entries)."""
    return [([id(p) for p in g["params"]], {k: v for k, v in g.items() if k != "params"}) for g in opt.param_groups]


def train(model, opt, steps, seed=1):
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x, y = torch.randn(4, 3, 32, 32, generator=g), torch.randint(0, 3, (4,), generator=g)
        opt.zero_grad()
        torch.nn.functional.cross_entropy(model(x), y).backward()
        opt.step()


def test_before_registration_timm_builds_the_last_token_after_it_builds_reptile():
    registry = OptimizerRegistry()
    registry.register(get_optimizer_info("adamw"))
    model = make_model()
    before = registry.create_optimizer(model, "reptile_adamw", **HYPER)
    assert type(before) is torch.optim.AdamW  # the silent fallback of issue 29
    assert reptile_timm.register(registry) == ["reptile_adamw"]
    after = registry.create_optimizer(model, "reptile_adamw", **HYPER)
    assert isinstance(after, ReptileOptimizer) and type(after.inner) is torch.optim.AdamW
    assert groups(after.inner) == groups(before)
    assert type(registry.create_optimizer(model, "adamw", **HYPER)) is torch.optim.AdamW  # others untouched


@pytest.mark.parametrize("name", ["sgd", "adamw", "lamb", "adafactor", "nesterov"])
def test_the_inner_optimizer_is_timms(name):
    model = make_model()
    kwargs = dict(HYPER, eps=1e-6) if get_optimizer_info(name).has_eps else HYPER
    reference = create_optimizer_v2(model, name, **kwargs)
    opt = create_optimizer_v2(model, "reptile_" + name, **kwargs)
    assert type(opt) is get_optimizer_class("reptile_" + name, bind_defaults=False)
    assert isinstance(opt, ReptileOptimizer) and type(opt.inner) is type(reference)
    assert groups(opt) == groups(reference)
    assert opt.inner.defaults == reference.defaults
    # timm's weight-decay groups: biases and norm weights (all 1-d) without decay.
    no_decay = {id(p) for p in model.parameters() if p.ndim <= 1}
    assert [(set(ids) == no_decay, entries["weight_decay"]) for ids, entries in groups(opt)] == [(True, 0.0),
                                                                                                  (False, 0.05)]


def test_layer_decay_and_the_timm_arguments_reach_the_inner_optimizer():
    model = make_model()
    kwargs = dict(HYPER, layer_decay=0.7, betas=(0.8, 0.9), foreach=False)
    reference = create_optimizer_v2(model, "adamw", **kwargs)
    opt = create_optimizer_v2(model, "reptile_adamw", **kwargs)
    assert len(opt.param_groups) > 2 and groups(opt) == groups(reference)
    assert {g["betas"] for g in opt.param_groups} == {(0.8, 0.9)}
    sgd = create_optimizer_v2(list(model.parameters()), "reptile_sgd", lr=0.1)  # params, not a model
    assert sgd.param_groups[0]["nesterov"] and sgd.param_groups[0]["momentum"] == 0.9


def test_reptile_keywords_defaults_and_errors():
    model = make_model()
    opt = create_optimizer_v2(model, "reptile_adamw", **HYPER)
    lookahead = inspect.signature(Lookahead).parameters
    assert opt.inner_steps == reptile_timm.DEFAULT_INNER_STEPS == lookahead["k"].default == 6
    assert opt.meta_optimizer.param_groups[0]["lr"] == reptile_timm.DEFAULT_META_LR == lookahead["alpha"].default
    opt = create_optimizer_v2(model, "reptile_adamw", **HYPER, reptile_inner_steps=3, reptile_meta_lr=0.25,
                              reptile_reset_inner_state=True, reptile_module=model)
    assert (opt.inner_steps, opt.meta_optimizer.param_groups[0]["lr"], opt.reset_inner_state) == (3, 0.25, True)
    assert not any(k.startswith("reptile") for g in opt.param_groups for k in g)
    with pytest.raises(ValueError, match=r"^Invalid inner_steps: 0$"):
        create_optimizer_v2(model, "reptile_adamw", reptile_inner_steps=0)
    with pytest.raises(ValueError, match=r"^Invalid meta_lr: -1.0$"):
        create_optimizer_v2(model, "reptile_adamw", reptile_meta_lr=-1)
    with pytest.raises(TypeError, match=r"Invalid inner_steps: 2.5 \(expected an int\)"):
        create_optimizer_v2(model, "reptile_adamw", reptile_inner_steps=2.5)
    with pytest.raises(TypeError, match="'reptile_k' for a Reptile optimizer.*reptile_inner_steps, reptile_meta_lr"):
        create_optimizer_v2(model, "reptile_adamw", reptile_k=6)


@pytest.mark.parametrize("name", ["adamw", "sgd"])
def test_training_matches_the_hand_built_wrapper_bit_for_bit(name):
    model, twin = make_model(), make_model()
    opt = create_optimizer_v2(model, "reptile_" + name, **HYPER, reptile_inner_steps=3)
    hand_built = ReptileOptimizer(create_optimizer_v2(twin, name, **HYPER), inner_steps=3, meta_lr=0.5)
    start = copy.deepcopy(model.state_dict())
    train(model, opt, 7)
    train(twin, hand_built, 7)
    assert opt.meta_step_count == hand_built.meta_step_count == 2
    for (key, value), other in zip(model.state_dict().items(), twin.state_dict().values(), strict=True):
        assert torch.equal(value, other), key
    assert not all(torch.equal(v, start[k]) for k, v in model.state_dict().items())
    # ...and Reptile did something: plain timm <name> ends elsewhere.
    plain = make_model()
    train(plain, create_optimizer_v2(plain, name, **HYPER), 7)
    assert not torch.equal(plain.fc.weight, model.fc.weight)


def test_names_that_are_not_registered_fail_as_timm_fails():
    model = make_model()
    with pytest.raises(ValueError, match=r"^Optimizer nosuch not found in registry$"):
        create_optimizer_v2(model, "nosuch")
    with pytest.raises(ValueError, match=r"^Optimizer reptile_nosuch not found in registry$"):
        create_optimizer_v2(model, "reptile_nosuch")
    with pytest.raises(ValueError, match=r"^Optimizer reptile_x_adamw not found in registry$"):
        create_optimizer_v2(model, "reptile_x_adamw")  # timm alone would build its last token, adamw
    for name in ("reptile_lookahead_adamw", "lookahead_reptile_adamw"):
        with pytest.raises(ValueError, match=f"Invalid optimizer name '{name}'.*use 'reptile_adamw'"):
            create_optimizer_v2(model, name)
    assert type(create_optimizer_v2(model, "lookahead_adamw")) is Lookahead  # timm's own prefix untouched


def test_one_registered_entry_per_timm_name():
    names = [n for n in list_optimizers() if not n.startswith("reptile_")]
    assert list_optimizers("reptile_*") == ["reptile_" + n for n in names]
    info = get_optimizer_info("reptile_sgd")
    assert (info.has_momentum, info.has_eps, info.defaults) == (True, False, {"nesterov": True})
    assert "sgd" in info.description and get_optimizer_info("reptile_adamw").has_betas
    params = [torch.nn.Parameter(torch.zeros(3))]
    opt = get_optimizer_class("reptile_sgd")(params, lr=0.1, momentum=0.9, reptile_inner_steps=2)
    assert type(opt) is get_optimizer_class("reptile_sgd", bind_defaults=False)
    assert isinstance(opt, ReptileOptimizer) and opt.inner_steps == 2 and opt.param_groups[0]["nesterov"]
    raw = get_optimizer_class("reptile_sgd", bind_defaults=False)(params, lr=0.1)
    assert not raw.param_groups[0]["nesterov"]


def test_register_is_idempotent_and_picks_up_names_registered_later(caplog):
    with caplog.at_level(logging.WARNING):
        assert reptile_timm.register() == []
    assert "already registered" not in caplog.text
    assert isinstance(default_registry.create_optimizer, reptile_timm._CreateOptimizer)
    assert not isinstance(default_registry.create_optimizer.original, reptile_timm._CreateOptimizer)
    registry = OptimizerRegistry()
    reptile_timm.register(registry)
    registry.register(OptimInfo(name="mysgd", opt_class=torch.optim.SGD, has_eps=False))
    assert reptile_timm.register(registry) == ["reptile_mysgd"]
    opt = registry.create_optimizer([torch.nn.Parameter(torch.zeros(2))], "reptile_mysgd", lr=0.1, momentum=0.)
    assert type(opt.inner) is torch.optim.SGD


# What timm's train.py does with the optimizer (train_one_epoch, then validate and save_checkpoint),
# call for call; train.py itself is in timm's repository, not in its wheel.
TRAIN_LOOP = """
import json, sys, torch
from timm.optim import create_optimizer_v2
torch.manual_seed(0)
model = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.Tanh(), torch.nn.Linear(3, 2))
optimizer = create_optimizer_v2(model, sys.argv[2], lr=0.1, reptile_inner_steps=3)
loader = [(torch.randn(2, 4), torch.randint(0, 2, (2,))) for _ in range(4)]  # 4 updates an epoch, L = 3
result = {"names": [type(optimizer).__name__, type(optimizer.inner).__name__, __name__], "epochs": []}
for epoch in range(2):
    second_order = hasattr(optimizer, "is_second_order") and optimizer.is_second_order
    model.train()
    optimizer.zero_grad()
    for input, target in loader:
        loss = torch.nn.functional.cross_entropy(model(input), target)
        loss.backward(create_graph=second_order)
        optimizer.step()
        optimizer.zero_grad()
    if hasattr(optimizer, "sync_lookahead"):
        optimizer.sync_lookahead()
    validated = [p.detach().clone() for p in model.parameters()]  # what validate() and the checkpoint see
    with optimizer.swap_meta_weights():
        meta = [p.detach().clone() for p in model.parameters()]
    result["epochs"].append({"second_order": second_order, "meta_steps": optimizer.meta_step_count,
                             "sees_meta_weights": all(torch.equal(v, m) for v, m in zip(validated, meta)),
                             "finite": all(bool(p.isfinite().all()) for p in validated)})
open(sys.argv[1], "w").write(json.dumps(result))
"""


@pytest.mark.parametrize("name", ["reptile_sgd", "reptile_adahessian"])
def test_the_launcher_runs_timms_train_loop_on_the_meta_weights(name, tmp_path, monkeypatch):
    """Through ``python -m reptile_opt.integrations.timm``: the names are registered in the script,
    and train.py's calls (``is_second_order`` for the backward, ``sync_lookahead()`` at the end of
    each epoch) leave the model on the meta weights for validation and the checkpoint, with 4
    updates an epoch and L = 3 (a meta step at update 3, then one on the epoch's last update)."""
    script, result = tmp_path / "train.py", tmp_path / "result.json"
    script.write_text(TRAIN_LOOP)
    monkeypatch.setattr("sys.argv", ["-m"])
    monkeypatch.setattr("sys.path", list(__import__("sys").path))
    reptile_timm._main([str(script), str(result), name])
    got = json.loads(result.read_text())
    inner = type(create_optimizer_v2([torch.nn.Parameter(torch.zeros(2))], name[len("reptile_"):])).__name__
    assert got["names"] == ["ReptileOptimizer", inner, "__main__"]
    second_order = name == "reptile_adahessian"
    assert got["epochs"] == [{"second_order": second_order, "meta_steps": 2 * (epoch + 1), "sees_meta_weights": True,
                              "finite": True} for epoch in range(2)]


def test_import_reptile_opt_stays_free_of_timm():
    """Only this integration module imports timm (importing reptile_opt registers nothing)."""
    for path in sorted((ROOT / "reptile_opt").rglob("*.py")):
        if path == ROOT / "reptile_opt" / "integrations" / "timm.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            modules = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            assert not any(m == "timm" or m.startswith("timm.") for m in modules), path
