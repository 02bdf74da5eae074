"""The depth trainer at full speed: the ``precision`` key (bf16 autocast, fp16 with a GradScaler),
and a DepthNet that compiles (replicate padding as slices and cat)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from depth_recipes import DepthNet
from depth_recipes.cli import main
from depth_recipes.models import ReplicatePadConv2d, replicate_pad
from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import ConfigError, Stage, create_recipe
from depth_recipes.recipes.config import MetaConfig, StageConfig
from depth_recipes.training import RunFolder
from depth_recipes.training.stages import FirstOrderMAMLStage, ReptileStage, SupervisedStage

from . import children
from .tiny import TINY

ROOT = Path(__file__).parents[1]


def same_weights(a: Path, b: Path) -> bool:
    first, second = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


# ---- the precision key ----------------------------------------------------------------------------


def test_precision_is_checked_in_one_line_naming_the_valid_values():
    with pytest.raises(ConfigError, match=r"^Invalid precision: 'bf32' \(valid: fp32, bf16, fp16\)$"):
        create_recipe("supervised", overrides={**TINY, "precision": "bf32"})
    assert create_recipe("supervised").config.precision == "fp32"


def test_fp16_is_refused_on_cpu_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "supervised", "precision=fp16", "device=cpu", "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "precision=fp16 needs a CUDA device" in error
    assert not out.exists()


def _killed_inside_the_stage(overrides: dict, folder: str) -> None:
    """(In a child) the supervised run, SIGKILLed right after its first checkpoint inside the stage."""
    children.kill_after_checkpoint(lambda run_folder, state: state["progress"]["stage"] == 0
                                   and state["progress"]["update"] > 0)
    children.train("supervised", overrides, folder)


@pytest.mark.slow
def test_bf16_supervised_trains_resumes_bit_identical_after_sigkill_and_scores(tmp_path):
    overrides = {**TINY, "precision": "bf16", "checkpoint_every": 2}
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    children.run_killed(_killed_inside_the_stage, overrides, str(killed))
    assert not RunFolder(killed).finished
    for out in (killed, reference):  # the resume, then the uninterrupted run, in this process (1 thread)
        run_recipe(create_recipe("supervised", overrides=overrides), out, progress=False)

    assert same_weights(reference, killed)
    assert RunFolder(killed).read_metrics() == RunFolder(reference).read_metrics()
    results = json.loads((killed / "results.json").read_text())
    assert results == json.loads((reference / "results.json").read_text())
    assert 0 < results["synthetic/va"]["abs_rel"] < float("inf")
    machines = RunFolder(killed).read_machines()
    assert [m["resumed"] for m in machines] == [False, True]
    assert all(m["precision"] == "bf16" and isinstance(m["bf16_native"], bool) for m in machines)
    # bf16 autocast changed the trajectory (it ran), but not by much.
    fp32 = run_recipe(create_recipe("supervised", overrides={**overrides, "precision": "fp32"}), tmp_path / "fp32",
                      progress=False)
    assert not same_weights(reference, tmp_path / "fp32")
    assert results["synthetic/va"]["abs_rel"] == pytest.approx(fp32["synthetic/va"]["abs_rel"], rel=0.05)


def test_the_meta_stage_trains_under_bf16(tmp_path):
    results = run_recipe(create_recipe("meta_only", overrides={**TINY, "precision": "bf16"}), tmp_path / "run",
                         progress=False)
    rows = RunFolder(tmp_path / "run").read_metrics()
    assert rows and all(r["stage"] == "meta" and 0 < r["loss"] < float("inf") and not r["skipped"] for r in rows)
    assert 0 < results["synthetic/va"]["abs_rel"] < float("inf")


def test_the_autocast_covers_forward_and_loss_and_keeps_fp32_weights():
    seen = []

    def loss(net, batch):
        seen.append(torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu"))
        out = net(batch["x"])
        seen.append(out.dtype)
        return torch.nn.functional.mse_loss(out.float(), batch["y"])

    from depth_recipes.training.runtime import resolve_precision

    model = torch.nn.Linear(3, 1)
    runner = SupervisedStage(Stage("train", "supervised", 1, StageConfig(batch_size=4)), model, loss, updates=1,
                             seed=0, precision=resolve_precision("bf16", torch.device("cpu")))
    list(runner.updates(model, [{"x": torch.randn(4, 3), "y": torch.randn(4, 1)}]))
    assert seen == [torch.bfloat16, torch.bfloat16]
    assert all(p.dtype == torch.float32 for p in model.parameters())


# ---- fp16's GradScaler: an overflow is retried, never a skipped update ----------------------------


def bn_net(seed=0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1), torch.nn.BatchNorm2d(4), torch.nn.Tanh(),
                               torch.nn.Conv2d(4, 1, 1))


def image_loss(net, batch):
    return torch.nn.functional.mse_loss(net(batch["x"]), batch["y"])


RUNNERS = {
    "supervised": (SupervisedStage, Stage("train", "supervised", 1,
                                          StageConfig(optimizer="adamw", lr=0.01, batch_size=4, accumulation_steps=2))),
    "reptile": (ReptileStage, Stage("meta", "reptile", 1, MetaConfig(inner_steps=3, inner_lr=0.05, batch_size=4))),
    "fomaml": (FirstOrderMAMLStage, Stage("meta", "fomaml", 1, MetaConfig(inner_steps=2, inner_lr=0.05,
                                                                          batch_size=4))),
}


@pytest.mark.parametrize("kind", list(RUNNERS))
def test_a_gradscaler_overflow_is_retried_at_the_halved_scale_and_is_no_skipped_update(kind):
    """GradScaler's loss scaling by powers of two is exact in fp32, so with forced overflows the
    scaled run (on CPU, fp32, for the mechanics fp16 uses on CUDA) equals the unscaled one bit for
    bit: the overflowing attempts leave no trace (no step, buffers put back), no update is skipped."""
    cls, stage = RUNNERS[kind]
    g = torch.Generator().manual_seed(1)
    batches = [{"x": torch.randn(4, 1, 6, 6, generator=g), "y": torch.randn(4, 1, 6, 6, generator=g)}
               for _ in range(4 * stage.batches_per_update)]
    plain_model, scaled_model = bn_net(), bn_net()
    plain = cls(stage, plain_model, image_loss, updates=4, seed=0, on_nonfinite="skip")
    scaled = cls(stage, scaled_model, image_loss, updates=4, seed=0, on_nonfinite="skip")
    scaled.scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 12)
    backward_passes = 0

    def overflow(grad):
        nonlocal backward_passes
        backward_passes += 1
        return torch.full_like(grad, float("inf")) if backward_passes in (2, 7) else grad

    scaled_model[0].weight.register_hook(overflow)
    plain_rows = list(plain.updates(plain_model, batches))
    scaled_rows = list(scaled.updates(scaled_model, batches))
    assert scaled.overflows == 2 and scaled.scaler.get_scale() == 2.0 ** 10
    assert scaled.optimizer.skipped_steps == 0 and not any(r["skipped"] for r in scaled_rows)
    assert [r["loss"] for r in scaled_rows] == [r["loss"] for r in plain_rows]
    for a, b in zip(plain_model.state_dict().values(), scaled_model.state_dict().values(), strict=True):
        assert torch.equal(a, b)  # weights and BatchNorm statistics
    assert scaled.state_dict()["scaler"]["scale"] == 2.0 ** 10


def test_a_non_finite_loss_under_the_scaler_goes_to_the_skip_policy():
    cls, stage = RUNNERS["reptile"]
    model = bn_net()
    runner = cls(stage, model, image_loss, updates=2, seed=0, on_nonfinite="skip")
    runner.scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 12)
    bad = {"x": torch.full((4, 1, 6, 6), float("nan")), "y": torch.zeros(4, 1, 6, 6)}
    good = {"x": torch.randn(4, 1, 6, 6), "y": torch.randn(4, 1, 6, 6)}
    rows = list(runner.updates(model, [bad, good]))
    assert [r["skipped"] for r in rows] == [True, False]
    assert runner.overflows == 0 and runner.optimizer.skipped_steps == 1
    assert all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fp16_supervised_and_meta_train_on_cuda(tmp_path):
    for name in ("supervised", "meta_only"):
        overrides = {**TINY, "precision": "fp16", "device": "cuda"}
        results = run_recipe(create_recipe(name, overrides=overrides), tmp_path / name, progress=False)
        assert 0 < results["synthetic/va"]["abs_rel"] < float("inf")
        state = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)
        assert state["progress"]["stage"] == 1


# ---- DepthNet compiles ------------------------------------------------------------------------------


def test_replicate_padding_as_slices_equals_the_conv_padding_mode():
    torch.manual_seed(0)
    old = torch.nn.Conv2d(5, 7, 3, padding=1, padding_mode="replicate")
    new = ReplicatePadConv2d(5, 7)
    assert old.state_dict().keys() == new.state_dict().keys()
    new.load_state_dict(old.state_dict())
    for shape in [(2, 5, 9, 7), (1, 5, 1, 1), (3, 5, 4, 16)]:
        x = torch.randn(shape, requires_grad=True)
        assert torch.equal(replicate_pad(x, 2), torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate"))
        y_old, y_new = old(x), new(x)
        assert torch.equal(y_old, y_new)
        g = torch.randn_like(y_old)
        grads_old = torch.autograd.grad(y_old, [x, old.weight], g)
        grads_new = torch.autograd.grad(y_new, [x, new.weight], g)
        for a, b in zip(grads_old, grads_new, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)  # the edge gradients sum in another order


def test_depthnet_state_dict_keys_are_those_of_the_padding_mode_formulation():
    net = DepthNet("test_resnet")
    keys = set(net.state_dict())
    assert "decoder.head.weight" in keys and "decoder.up.0.0.weight" in keys
    assert not any(isinstance(m, torch.nn.Conv2d) and m.padding_mode != "zeros" for m in net.modules())
    # a weights file of the former decoder loads (the keys and shapes are the same)
    torch.manual_seed(0)
    old_head = torch.nn.Conv2d(net.decoder.head.in_channels, 1, 3, padding=1, padding_mode="replicate")
    net.decoder.head.load_state_dict(old_head.state_dict())


# SGD, not the default AdamW: Adam's step is about ±lr wherever a gradient is near zero, so it turns
# rounding there into steps of lr and the weights could be compared only loosely.
SGD = {"train.optimizer": "sgd", "train.lr": 0.05}


@pytest.mark.slow
def test_model_compile_trains_evaluates_and_ends_as_the_eager_run_to_rounding(tiny_run, tmp_path, caplog):
    """`model.compile=true` through the trainer: the DepthNet (replicate padding as slices and cat)
    compiled by inductor for training and for evaluation, its trajectory, weights, BatchNorm
    statistics and scores those of the same run in eager mode to rounding, its compile time logged."""
    eager = RunFolder(tiny_run("supervised", **SGD))
    out = tmp_path / "compiled"
    with caplog.at_level("INFO", logger="depth_recipes"):
        results = run_recipe(create_recipe("supervised", overrides={**TINY, **SGD, "model.compile": True}), out,
                             progress=False)
    compiled = RunFolder(out)
    assert "model.compile: the first update of stage supervised took" in caplog.text
    assert [m["compile"] for m in compiled.read_machines()] == [True]
    losses, eager_losses = ([r["loss"] for r in run.read_metrics() if "loss" in r] for run in (compiled, eager))
    assert len(losses) == 4 and losses == pytest.approx(eager_losses, rel=1e-4)
    first, second = load_file(eager.weights), load_file(compiled.weights)
    assert first.keys() == second.keys()
    for name in first:
        torch.testing.assert_close(second[name], first[name], rtol=1e-4, atol=1e-5,
                                   msg=lambda message, name=name: f"{name}: {message}")
    scores, eager_scores = results["synthetic/va"], eager.read_results()["synthetic/va"]
    assert scores.keys() == eager_scores.keys() and "abs_rel" in scores
    for metric, value in eager_scores.items():
        assert scores[metric] == (pytest.approx(value, rel=1e-4, abs=1e-6) if isinstance(value, float) else value)
