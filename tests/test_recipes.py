"""The recipes end to end on a tiny encoder: run folders, resume (mid-stage and at every stage
boundary), determinism, configs, the stage runners' logged columns."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from depth_recipes import DepthNet
from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import ConfigError, Stage, compute_matched_overrides, create_recipe, list_recipes
from depth_recipes.recipes.config import MetaConfig, StageConfig, config_to_yaml, load_config
from depth_recipes.training import ReptileStage, RunFolder, SupervisedStage, stage_runner

from . import children
from .tiny import TINY

RECIPES = ["supervised", "meta_only", "meta_init", "pretrain", "grad_accum", "maml"]
STAGES = {"supervised": ["supervised"], "meta_only": ["meta"], "meta_init": ["meta", "supervised"],
          "pretrain": ["pretrain", "supervised"], "grad_accum": ["pretrain", "supervised"],
          "maml": ["meta", "supervised"]}


MULTI_STAGE = ["meta_init", "pretrain", "grad_accum", "maml"]  # grad_accum: setting 1


def run(name, out, **overrides):
    return run_recipe(create_recipe(name, overrides={**TINY, **overrides}), out, progress=False)


def same_weights(a: Path, b: Path) -> bool:
    first, second = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


def test_registry_lists_the_papers_recipes():
    assert list_recipes() == RECIPES
    with pytest.raises(ConfigError, match="valid: supervised, meta_only"):
        create_recipe("meta-init")


@pytest.mark.parametrize("name", [n if n == "supervised" else pytest.param(n, marks=pytest.mark.slow)
                                  for n in RECIPES])
def test_recipe_end_to_end(tiny_run, name):
    folder = RunFolder(tiny_run(name))
    results = run_recipe(create_recipe(name, overrides=TINY), folder.path, progress=False)  # finished: read back
    assert folder.finished
    assert load_config(folder.config).recipe == name
    rows = folder.read_metrics()
    assert [r["stage"] for r in rows if r["stage"] != "eval"] == sorted(
        (r["stage"] for r in rows), key=STAGES[name].index)
    assert {r["stage"] for r in rows} == set(STAGES[name])
    assert all({"epoch", "step", "loss"} <= set(r) and r["loss"] > 0 for r in rows)
    saved = json.loads(folder.results.read_text())
    assert saved == json.loads(json.dumps(results))
    assert {"mae", "abs_rel", "rmse", "delta1", "delta2", "delta3"} <= set(saved["synthetic/va"])
    checkpoint = torch.load(folder.checkpoint, weights_only=True)
    net = DepthNet("test_resnet")
    net.load_state_dict(load_file(folder.weights))
    assert all(torch.equal(v, checkpoint["model"][k]) for k, v in net.state_dict().items())
    assert checkpoint["progress"]["stage"] == len(STAGES[name]) and checkpoint["optimizer"] is None


@pytest.mark.slow
def test_meta_rows_carry_the_inner_trajectorys_columns(tiny_run):
    rows = [r for r in RunFolder(tiny_run("meta_init")).read_metrics() if r["stage"] == "meta"]
    assert rows and all({"loss", "loss_first", "loss_last", "loss_drop", "explore_distance"} <= set(r) for r in rows)
    for r in rows:
        assert r["loss_drop"] == pytest.approx(1 - r["loss_last"] / r["loss_first"])
        assert r["explore_distance"] > 0


def test_explore_distance_is_the_inner_trajectorys_displacement():
    """With meta_lr β the meta step moves θ⁰ by β(θᴸ − θ⁰): ‖Δθ⁰‖ / β is ‖θᴸ − θ⁰‖."""
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    settings = MetaConfig(inner_steps=3, inner_lr=0.1, meta_lr=0.25, batch_size=4)
    stage = Stage("meta", "reptile", 1, settings)
    assert stage_runner(stage) is ReptileStage

    def loss(net, batch):
        return torch.nn.functional.mse_loss(net(batch["x"]), batch["y"])

    runner = ReptileStage(stage, model, loss, updates=2, seed=0)
    batches = [{"x": torch.randn(4, 3), "y": torch.randn(4, 1)} for _ in range(2)]
    for batch in batches:
        start = [p.detach().clone() for p in model.parameters()]
        (row,) = list(runner.updates(model, [batch]))
        moved = sum(float((p.detach() - s).pow(2).sum()) for p, s in zip(model.parameters(), start, strict=True)) ** 0.5
        assert row["explore_distance"] == pytest.approx(moved / settings.meta_lr, rel=1e-5)
        assert row["loss_drop"] == pytest.approx(1 - row["loss_last"] / row["loss_first"])


@pytest.mark.parametrize("optimizer", ["adamw", "adam", "sgd"])
def test_supervised_stage_fuses_adam_and_follows_the_unfused_reference(optimizer):
    """Adam/AdamW take torch's fused kernel (one pass per tensor): the trajectory is the for-loop
    implementation's up to rounding. SGD is left as it is."""
    def loss(net, batch):
        return torch.nn.functional.mse_loss(net(batch["x"]), batch["y"])

    def net():
        torch.manual_seed(0)
        return torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))

    settings = StageConfig(lr=0.01, weight_decay=0.1, optimizer=optimizer, batch_size=4)
    model, reference = net(), net()
    runner = SupervisedStage(Stage("train", "supervised", 1, settings), model, loss, updates=5, seed=0)
    assert runner.optimizer.defaults.get("fused") is (None if optimizer == "sgd" else True)
    make = {"adamw": torch.optim.AdamW, "adam": torch.optim.Adam, "sgd": torch.optim.SGD}[optimizer]
    plain = make(reference.parameters(), lr=0.01, weight_decay=0.1, foreach=False)
    batches = [{"x": torch.randn(4, 3), "y": torch.randn(4, 1)} for _ in range(5)]
    assert len(list(runner.updates(model, batches))) == 5
    for batch in batches:
        plain.zero_grad()
        loss(reference, batch).backward()
        plain.step()
    for p, q in zip(model.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("poison, finite", [(float("nan"), False), (float("inf"), False), (3e30, True)])
def test_supervised_stage_checks_every_gradient_not_only_the_loss(poison, finite):
    """A finite loss whose gradient has one NaN or inf element raises with the weights untouched;
    a huge finite gradient (its squared norm overflows float32) is still taken."""
    from depth_recipes.training.stages import DivergedError

    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    weight = model[2].weight
    weight.register_hook(lambda grad: grad.index_fill(1, torch.tensor([5]), poison))

    def loss(net, batch):
        return torch.nn.functional.mse_loss(net(batch["x"]), batch["y"])

    runner = SupervisedStage(Stage("train", "supervised", 1, StageConfig(optimizer="sgd", lr=1e-31, batch_size=4)),
                             model, loss, updates=1, seed=0)
    before = [p.detach().clone() for p in model.parameters()]
    batches = [{"x": torch.randn(4, 3), "y": torch.randn(4, 1)}]
    if finite:
        assert len(list(runner.updates(model, batches))) == 1
        assert not torch.equal(weight, before[2])  # the step was taken
    else:
        with pytest.raises(DivergedError, match="non-finite"):
            list(runner.updates(model, batches))
        assert all(torch.equal(p, q) for p, q in zip(model.parameters(), before, strict=True))


def test_stage_kinds_are_checked():
    with pytest.raises(ValueError, match="Invalid stage kind: 'maml' \\(valid: supervised, reptile, fomaml\\)"):
        Stage("meta", "maml", 1, MetaConfig())


@pytest.mark.slow
def test_grad_accum_setting_2_accumulates_inside_dsl(tmp_path):
    recipe = create_recipe("grad_accum", overrides={**TINY, "grad_accum.setting": 2})
    (stage,) = recipe.stages()
    assert (stage.name, stage.settings.accumulation_steps, stage.settings.lr) == ("supervised", 2, 6e-4)
    run_recipe(recipe, tmp_path, progress=False)
    rows = RunFolder(tmp_path).read_metrics()
    assert [r["step"] for r in rows] == [2, 4]  # 2 train rooms × 8 views: 4 batches of 4, 2 per update


@pytest.mark.slow
def test_same_config_and_seed_give_bit_identical_weights(tiny_run, tmp_path):
    run("meta_init", tmp_path / "b")
    run("meta_init", tmp_path / "c", seed=1)
    assert same_weights(tiny_run("meta_init"), tmp_path / "b")
    assert not same_weights(tiny_run("meta_init"), tmp_path / "c")


@pytest.mark.slow
def test_testing_does_not_touch_training(tiny_run, tmp_path):
    # Grids share cells whose configs differ only in their test sets (bench_baselines copies
    # Tables 2-3's); that is sound only if building and scoring other test sets, at the end or
    # during training, leaves the trained weights alone.
    options = {**TINY["data.options"], "synthetic/nyu": {"environments": 2, "views_per_environment": 3}}
    run("meta_init", tmp_path / "more", eval_every=1, **{"data.test": ["synthetic/nyu", "synthetic/va"],
                                                         "data.options": options})
    assert any(r["stage"] == "eval" for r in RunFolder(tmp_path / "more").read_metrics())
    assert same_weights(tiny_run("meta_init"), tmp_path / "more")


def test_finished_folder_trains_nothing(tiny_run):
    folder = tiny_run("supervised")
    first = json.loads((folder / "results.json").read_text())
    mtime = (folder / "model.safetensors").stat().st_mtime_ns
    assert run("supervised", folder) == first
    assert (folder / "model.safetensors").stat().st_mtime_ns == mtime


def test_run_folder_of_another_recipe_or_config_is_refused(tiny_run_copy):
    tmp_path = tiny_run_copy("supervised")
    with pytest.raises(ConfigError, match="holds a run of recipe 'supervised'"):
        run("meta_init", tmp_path)
    (tmp_path / "results.json").unlink()  # unfinished: the config must match to resume
    with pytest.raises(ConfigError, match="another config"):
        run("supervised", tmp_path, seed=5)


def test_one_merge_of_every_override_resolves_as_one_key_at_a_time():
    """build_config sets the overrides in one merge (each merge copies the whole config); the merge of
    one key at a time is its reference: the presets, the tiny runs' overrides and a mix of nested
    sections, dotted keys and data.options agree."""
    from omegaconf import OmegaConf

    from depth_recipes.recipes import config
    from depth_recipes.recipes.presets import AUTHORS_PRESET, BENCH_PRESET

    base = OmegaConf.structured(config.RecipeConfig(recipe="meta_init"))
    mixed = {"meta": {"epochs": 2, "batch_size": 8}, "meta.epochs": 3, "data.size": [48, 64],
             "data.options": {"synthetic/va": {"environments": 2}}, "model.encoder_args": {"drop_rate": 0.1}}
    for dotted in (AUTHORS_PRESET, BENCH_PRESET, TINY, config.parse_overrides(mixed), {**BENCH_PRESET, **TINY}):
        assert OmegaConf.to_yaml(config._merge(base, dotted)) == OmegaConf.to_yaml(config._merge_each(base, dotted))
    with pytest.raises(ConfigError, match=r"Unknown config key 'meta.epoch'; did you mean meta.epochs"):
        config._merge(base, {"train.epochs": 2, "meta.epoch": 1})
    with pytest.raises(ConfigError, match=r"Invalid value for data.size.0: Cannot merge incompatible container"):
        config._merge(base, {"data.size.0": 32})  # was a TypeError's traceback


@pytest.mark.slow
def test_authors_preset(tmp_path):
    recipe = create_recipe("meta_only", preset="authors", overrides=TINY)
    config = recipe.config
    assert (config.meta.mode, config.meta.meta_lr, config.meta.inner_lr) == ("fresh", 0.1, 1e-3)
    assert config.meta.discard_bn_stats and config.loss.smoothness_weight == 0.001
    assert (config.train.optimizer, config.train.schedule, config.train.min_lr) == ("adam", "cosine", 1e-6)
    run_recipe(recipe, tmp_path, progress=False)
    # BatchNorm statistics of the inner trajectories are discarded: the init's remain.
    net = DepthNet("test_resnet")
    trained = load_file(tmp_path / "model.safetensors")
    assert all(torch.equal(trained[k], v) for k, v in net.state_dict().items() if "running" in k)
    assert len(RunFolder(tmp_path).read_metrics()) == 16 // 4 // 2  # fresh: L batches per meta-iteration


@pytest.mark.slow
def test_cosine_schedule_anneals_to_min_lr(tmp_path):
    run("supervised", tmp_path, **{"train.schedule": "cosine", "train.min_lr": 1e-5, "train.epochs": 2})
    lrs = [r["lr"] for r in RunFolder(tmp_path).read_metrics()]  # the lr each update used
    updates = len(lrs)  # 2 epochs of 4 batches
    expected = [1e-5 + (3e-4 - 1e-5) * (1 + math.cos(math.pi * t / updates)) / 2 for t in range(updates)]
    assert updates == 8 and lrs == pytest.approx(expected)


def test_derived_defaults_follow_the_paper():
    assert create_recipe("meta_init", **{"model.encoder": "resnet50"}).config.meta.inner_lr == 1e-3
    assert create_recipe("meta_init", **{"model.encoder": "convnext_base"}).config.meta.inner_lr == 5e-4
    assert create_recipe("meta_init", **{"meta.inner_lr": 0.01}).config.meta.inner_lr == 0.01
    assert create_recipe("supervised", **{"data.train": "synthetic/hypersim"}).config.model.max_depth == 20.0
    assert create_recipe("supervised").config.model.max_depth == 10.0
    assert create_recipe("meta_only").config.meta.epochs == 15  # as many epochs as DSL
    assert create_recipe("grad_accum", **{"grad_accum.steps": 8}).config.grad_accum.lr == pytest.approx(2.4e-3)


def test_compute_matched_overrides():
    recipe = create_recipe("meta_init", overrides={**TINY, "meta.epochs": 2, "train.epochs": 3})
    assert compute_matched_overrides(recipe.config, recipe.stages()) == {"train.epochs": 2 * 2 + 3,
                                                                         "train.batch_size": 4}
    fresh = create_recipe("meta_init", overrides={**TINY, "meta.mode": "fresh", "meta.epochs": 2})
    assert compute_matched_overrides(fresh.config, fresh.stages())["train.epochs"] == 2 + 1
    with pytest.raises(ConfigError, match="one batch size"):
        compute_matched_overrides(recipe.config, create_recipe("meta_init", **{"train.batch_size": 3}).stages())


@pytest.mark.parametrize("override, message", [
    ({"trian.epochs": 3}, "Unknown config key 'trian.epochs'; did you mean train.epochs"),
    ({"train.epochs": "many"}, "Invalid value for train.epochs"),
    ({"data.train": "synthetic/mars"}, "Unknown dataset 'synthetic/mars'; valid: "),
    ({"meta.mode": "other"}, "Invalid meta.mode: 'other' \\(valid: same, fresh\\)"),
    ({"preset": "mine"}, "Invalid preset: 'mine' \\(valid: paper, authors"),
    ({"data.size": [64]}, "Invalid data.size"),
    ({"meta.inner_steps": 0}, "Invalid meta.inner_steps: 0"),
    ({"train.optimizer": "lion"}, "valid: adamw, adam, sgd"),
    ({"train.lr": -1e-3}, "Invalid train.lr: -0.001 \\(must be finite and ≥ 0\\)"),
    ({"meta.meta_lr": float("nan")}, "Invalid meta.meta_lr: nan"),
    ({"data.train_limit": 0}, "Invalid data.train_limit: 0"),
])
def test_bad_config_values(override, message):
    with pytest.raises(ConfigError, match=message):
        create_recipe("meta_init", overrides=override)


def test_config_round_trips_through_yaml_and_files(tmp_path):
    recipe = create_recipe("maml", overrides=["model.encoder=resnet18", "data.size=[64,48]",
                                              "data.test=[synthetic/va,synthetic/nyu]", "meta.inner_steps=3"])
    path = tmp_path / "config.yaml"
    path.write_text(recipe.to_yaml())
    assert config_to_yaml(load_config(path)) == recipe.to_yaml()
    again = create_recipe("maml", config_file=path)
    assert again.config == recipe.config
    assert create_recipe("maml", config_file=path, overrides=["seed=3"]).config.seed == 3
    with pytest.raises(ConfigError, match="names recipe 'maml'"):
        create_recipe("supervised", config_file=path)
    with pytest.raises(ConfigError, match="not found"):
        create_recipe("maml", config_file=tmp_path / "missing.yaml")


def _wait_for_meta_checkpoint(folder: Path, child, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert child.is_alive(), "the run ended before it could be killed"
        if (folder / "checkpoint.pt").is_file():
            try:
                progress = torch.load(folder / "checkpoint.pt", weights_only=True)["progress"]
            except Exception:
                progress = None
            if progress and progress["stage"] == 0 and progress["update"] > 0:
                return
        time.sleep(0.05)
    raise AssertionError("no checkpoint inside the meta stage")


@pytest.mark.slow
def test_sigkill_mid_meta_stage_resumes_bit_identical(tmp_path):
    overrides = {**TINY, "meta.epochs": 2, "checkpoint_every": 2, "meta.augment": True,  # its RNG resumes too
                 "data.options": {**TINY["data.options"],
                                  "synthetic/replica": {"environments": 3, "views_per_environment": 16}}}
    reference = tmp_path / "reference"
    run_recipe(create_recipe("meta_init", overrides=overrides), reference, progress=False)

    killed = tmp_path / "killed"
    child = children.start(children.train, "meta_init", overrides, str(killed))
    try:
        _wait_for_meta_checkpoint(killed, child)
    finally:
        child.kill()  # SIGKILL, wherever it is
        child.join()
    assert not RunFolder(killed).finished
    run_recipe(create_recipe("meta_init", overrides=overrides), killed, progress=False)  # the rerun

    assert same_weights(reference, killed)
    assert RunFolder(killed).read_metrics() == RunFolder(reference).read_metrics()
    assert json.loads((killed / "results.json").read_text()) == json.loads((reference / "results.json").read_text())


def _killed_at_boundary(name: str, overrides: dict, folder: str, boundary: int) -> None:
    """(In a child) the run, SIGKILLed right after the checkpoint that starts stage ``boundary``."""
    start = {"stage": boundary, "epoch": 0, "update": 0, "step": 0}
    children.kill_after_checkpoint(lambda run_folder, state: state["progress"] == start)
    children.train(name, overrides, folder)


@pytest.mark.slow
@pytest.mark.parametrize("name", MULTI_STAGE)
def test_sigkill_at_every_stage_boundary_resumes_bit_identical(tiny_run, tmp_path, name):
    """A kill right after a stage-boundary checkpoint (which holds no optimizer state) loses
    nothing: the rerun starts the next stage afresh and ends as the uninterrupted run. The kill
    points are the stage changes in the reference run's own metrics.jsonl, and the end of the
    last stage (before the final evaluation)."""
    reference = RunFolder(tiny_run(name))
    stages = list(dict.fromkeys(r["stage"] for r in reference.read_metrics() if r["stage"] != "eval"))
    assert stages == STAGES[name]
    for boundary in range(1, len(stages) + 1):
        killed = RunFolder(tmp_path / f"killed-at-{boundary}")
        children.run_killed(_killed_at_boundary, name, TINY, str(killed.path), boundary)
        assert torch.load(killed.checkpoint, weights_only=True)["optimizer"] is None and not killed.finished
        run(name, killed.path)  # the same command again
        assert same_weights(reference.path, killed.path), boundary
        assert killed.read_metrics() == reference.read_metrics()
        assert killed.read_results() == reference.read_results()


@pytest.mark.slow
def test_workers_give_the_same_run(tiny_run, tmp_path):
    run("meta_init", tmp_path / "workers", **{"data.num_workers": 2})
    assert same_weights(tiny_run("meta_init"), tmp_path / "workers")


def test_imagenet_init_through_pretrained_path(tmp_path):
    import timm

    weights = tmp_path / "encoder.pth"
    encoder = timm.create_model("test_resnet")
    torch.save(encoder.state_dict(), weights)
    run("supervised", tmp_path / "run", **{"model.pretrained_path": str(weights), "train.epochs": 0})
    trained = load_file(tmp_path / "run" / "model.safetensors")
    assert torch.equal(trained["encoder.conv1.0.weight"], encoder.state_dict()["conv1.0.weight"])


@pytest.mark.slow
def test_periodic_evaluation_and_tensorboard(tmp_path):
    run("supervised", tmp_path, **{"train.epochs": 2, "eval_every": 1})
    evals = [r for r in RunFolder(tmp_path).read_metrics() if r["stage"] == "eval"]
    assert [r["epoch"] for r in evals] == [0, 1] and all("abs_rel/synthetic/va" in r for r in evals)
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))


def test_unavailable_device_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="Invalid device: 'gpu'"):
        run("supervised", tmp_path, device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            run("supervised", tmp_path, device="cuda")


class PoisonedTrainData(torch.utils.data.Dataset):
    """Training image ``index``'s pixels are NaN: whichever update draws it is skipped."""

    def __init__(self, dataset, index=5):
        self.dataset, self.index = dataset, index

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        item = self.dataset[index]
        return {**item, "image": torch.full_like(item["image"], float("nan"))} if index == self.index else item


def poison_training_data(monkeypatch):
    import depth_recipes.training.trainer as trainer

    create = trainer.create_train_dataset
    monkeypatch.setattr(trainer, "create_train_dataset", lambda config: PoisonedTrainData(create(config)))


def _killed_after_a_skip(name: str, overrides: dict, folder: str) -> None:
    """(In a child) the run on poisoned data, SIGKILLed right after the checkpoint that follows its
    first skipped update."""
    poison_training_data(pytest.MonkeyPatch())  # never undone: the child ends by SIGKILL
    children.kill_after_checkpoint(lambda run_folder, state: bool((rows := run_folder.read_metrics())
                                                                   and rows[-1].get("skipped")))
    children.train(name, overrides, folder)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["meta_only", "grad_accum", "maml"])  # Reptile, GradientAccumulation, FOMAML
def test_a_kill_right_after_a_skipped_update_resumes_bit_identical(tmp_path, monkeypatch, name):
    """A NaN training image under on_nonfinite=skip: its update is skipped (weights, inner state and
    BatchNorm statistics put back), logged as a row with "skipped": true, and the checkpoint right
    after it resumes to the uninterrupted run, bit for bit, with finite weights that evaluate.
    Before the wrapper contract the skipped row merged into the next, and a skip left NaN in the
    running statistics (or, under accumulation, in every later gradient)."""
    overrides = {**TINY, "on_nonfinite": "skip", "checkpoint_every": 1, "data.train_limit": 16, "data.test_limit": 1}
    killed = tmp_path / "killed"
    children.run_killed(_killed_after_a_skip, name, overrides, str(killed))
    assert RunFolder(killed).read_metrics()[-1]["skipped"] and not RunFolder(killed).finished
    poison_training_data(monkeypatch)
    reference = tmp_path / "reference"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the killed process: the same kernels, the same rounding
    try:
        for out in (killed, reference):  # the resume, then the uninterrupted run
            run_recipe(create_recipe(name, overrides=overrides), out, progress=False)
    finally:
        torch.set_num_threads(threads)

    rows = RunFolder(reference).read_metrics()
    assert any(r.get("skipped") for r in rows) and not all(r.get("skipped", True) for r in rows)
    assert same_weights(reference, killed)
    assert RunFolder(killed).read_metrics() == rows
    assert RunFolder(killed).read_results() == RunFolder(reference).read_results()


def test_every_stage_kind_has_one_runner_and_its_section():
    from depth_recipes.recipes.stage import STAGE_KINDS
    from depth_recipes.training.stages import STAGE_RUNNERS

    assert set(STAGE_RUNNERS) == set(STAGE_KINDS)
    assert all(runner.kind == kind for kind, runner in STAGE_RUNNERS.items())
    sections = {name: [s.section for s in create_recipe(name).stages()] for name in list_recipes()}
    assert sections["pretrain"] == ["pretrain", "train"]
    assert sections["meta_init"] == ["meta", "train"] and sections["maml"] == ["meta", "train"]
    assert sections["grad_accum"] == ["train", "train"]  # setting 1's first stage trains on train's settings


def test_a_run_leaves_the_process_deterministic_setting_as_it_was(tmp_path):
    """The run is deterministic inside; the caller's torch settings are theirs afterwards."""
    assert not torch.are_deterministic_algorithms_enabled()
    run("supervised", tmp_path)
    assert not torch.are_deterministic_algorithms_enabled()
