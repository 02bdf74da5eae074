"""The one trainer every recipe runs on: its stages in order, checkpoints, logs, the final test.

The same command resumes a killed run from ``checkpoint.pt`` and ends bit-identical to an
uninterrupted one: a checkpoint (every ``checkpoint_every`` optimizer steps, at the next update
boundary, and at every stage boundary) holds the model, the stage's optimizer state, the RNG
states and the position in the data (stage, epoch, update); the epoch orders are drawn from
(seed, stage, epoch), so no loader state is saved. A checkpoint written at a stage boundary
holds no optimizer state: the next stage starts afresh from its weights.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from ..dpt import DPTDepthNet
from ..losses import DepthLoss
from ..models import DepthNet, build_factory_model
from ..recipes.config import ConfigError, RecipeConfig, config_to_yaml
from ..recipes.stage import Stage
from .data import EpochOrder, create_train_dataset, epoch_loader, median_depth
from .loggers import MetricsLogger
from .run_folder import MAX_SKIPPED_SHARE, SKIPPED_FIELD, DamagedFileError, RunFolder, SkippedUpdatesError, load_weights
from .runtime import (
    bars_disabled,
    bf16_native,
    deterministic_algorithms,
    init_distributed,
    machine_info,
    resolve_device,
    resolve_precision,
    seed_everything,
    seed_of,
)
from .stages import StageRunner, stage_runner

__all__ = ["Trainer", "build_model", "Evaluate"]

logger = logging.getLogger(__name__)

# (model, config, progress) -> {test dataset: metrics}: the evaluation layer's evaluate_all.
Evaluate = Callable[..., dict[str, dict[str, float]]]
"""The type of the evaluation function the trainer takes: (model, config, progress) → {test set: metrics}."""


def build_model(config: RecipeConfig, init_depth: float | None = None) -> nn.Module:
    """The run's model: a DepthNet, a DPTDepthNet (``model.decoder=dpt``) or the user's own
    (``model.factory``); ``init_depth`` (metres) overrides ``model.init_depth``. Own models get it
    through their ``set_init_depth(depth)`` hook where they have one (docs/models.md)."""
    init_depth = config.model.init_depth if init_depth is None else init_depth
    if config.model.factory is not None:
        return _own_model(config, init_depth)
    try:
        if config.model.decoder == "dpt":
            dpt = DPTDepthNet(config.model.encoder, img_size=tuple(config.data.size),
                              pretrained=config.model.pretrained, pretrained_path=config.model.pretrained_path,
                              min_depth=config.model.min_depth, max_depth=config.model.max_depth,
                              init_depth=init_depth, layer_scale_init=config.model.layer_scale_init,
                              encoder_args=config.model.encoder_args)
            _check_patch(dpt, config)
            return dpt
        return DepthNet(config.model.encoder, pretrained=config.model.pretrained,
                        pretrained_path=config.model.pretrained_path, min_depth=config.model.min_depth,
                        max_depth=config.model.max_depth, init_depth=init_depth,
                        layer_scale_init=config.model.layer_scale_init)
    except ConfigError:
        raise
    except ValueError as error:  # an unknown encoder, a depth range that cannot hold: the config's
        raise ConfigError(f"model: {str(error).splitlines()[0]}") from None


def _check_patch(model: DPTDepthNet, config: RecipeConfig) -> None:
    """A ViT takes images whose sides its patch divides (eval and export resize to ``data.size``
    too): another size is refused here, naming the sizes on either side."""
    size, patch = list(config.data.size), model.patch
    if all(side % p == 0 for side, p in zip(size, patch, strict=True)):
        return
    below = [max(p, side // p * p) for side, p in zip(size, patch, strict=True)]
    above = [-(-side // p) * p for side, p in zip(size, patch, strict=True)]
    raise ConfigError(f"{model_key(config)} cannot take data.size={size}: its patch {patch[0]}×{patch[1]} must divide "
                      f"each side (data.size={below} or {above})")


def _own_model(config: RecipeConfig, init_depth: float | None) -> nn.Module:
    try:
        model = build_factory_model(config.model.factory, config.model.factory_args)
    except ValueError as error:  # not importable, not a Module, arguments it does not take
        raise ConfigError(f"Invalid model.factory={config.model.factory}: {error}") from None
    hook = getattr(model, "set_init_depth", None)
    if init_depth is not None and callable(hook):
        hook(float(init_depth))
    elif config.model.init_depth is not None:  # asked for, and nothing to apply it to: refused
        raise ConfigError(f"Invalid model.init_depth with model.factory={config.model.factory}: its model has no "
                          "set_init_depth(depth) hook (docs/models.md, your own model)")
    return model


def model_key(config: RecipeConfig) -> str:
    """The config key that names the run's model, for messages: model.factory=... or model.encoder=..."""
    if config.model.factory is not None:
        return f"model.factory={config.model.factory}"
    return f"model.encoder={config.model.encoder}" + (" (model.decoder=dpt)" if config.model.decoder == "dpt" else "")


def _batch_errors_named(updates: Iterator[dict], stage: Stage, config: RecipeConfig) -> Iterator[dict]:
    """A stage's updates, the config's mistakes that only training meets turned into one-line
    ConfigErrors: BatchNorm's refusal of a single value per channel (a batch of one image that
    reaches a 1 × 1 feature map), naming the batch size; an own model whose output carries no
    gradient, or has another shape in train mode than in eval mode, naming the factory."""
    try:
        yield from updates
    except (RuntimeError, ValueError) as error:
        text = str(error)
        if config.model.factory is not None and "does not require grad" in text:
            raise ConfigError(f"{model_key(config)}: its output carries no gradient to its parameters (detached, "
                              "or computed under no_grad), so nothing trains") from error
        if config.model.factory is not None and "pred and gt differ in shape" in text:
            raise ConfigError(f"{model_key(config)} in train mode gives depth of another shape than in eval mode "
                              f"({text.splitlines()[0].partition(': ')[2]}): its output must be B × 1 × H × W in "
                              "both (docs/models.md)") from error
        if "Expected more than 1 value per channel when training" not in text:
            raise
        section = stage.section
        halves = " (maml trains on its support and query halves)" if stage.kind == "fomaml" else ""
        raise ConfigError(f"Stage {stage.name}: {section}.batch_size={stage.batch_size}{halves} at data.size="
                          f"{list(config.data.size)} gives BatchNorm a single value per channel (one image reaches a "
                          f"1 × 1 feature map); raise {section}.batch_size or data.size") from error


def _position(stage: int, epoch: int = 0, update: int = 0, step: int = 0) -> dict[str, int]:
    return {"stage": stage, "epoch": epoch, "update": update, "step": step}


class Trainer:
    """Runs a recipe's stages into a run folder and tests the result with ``evaluate``.

    ``evaluate(model, config, progress=...)`` gives ``results.json`` (and the ``eval`` rows of
    ``eval_every``); ``depth_recipes.protocols.evaluate_all`` is what recipes use (``depth_recipes.pipeline``).
    """

    def __init__(self, config: RecipeConfig, stages: list[Stage], out: str | os.PathLike, *,
                 evaluate: Evaluate, progress: bool | None = None) -> None:
        self.config, self.stages, self.run = config, stages, RunFolder(out)
        self.evaluate, self.progress = evaluate, progress
        self.rank, self.world_size = init_distributed(config.device)
        self.device = resolve_device(config.device)
        if self.world_size > 1 and self.device.type == "cuda":
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        self.precision = resolve_precision(config.precision, self.device)  # fp16 off CUDA: refused here
        self.compiled: nn.Module | None = None  # model.compile: the network torch.compile'd, once per process
        self.loss_fn = DepthLoss(config.loss.smoothness_weight)
        self.logger: MetricsLogger | None = None

    def loss(self, model: nn.Module, batch: dict) -> Tensor:
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        return self.loss_fn(model(batch["image"]), batch["depth"], batch["valid"], batch["image"])

    def runner(self, index: int, model: nn.Module, updates: int) -> StageRunner:
        """The object that trains stage ``index`` (its optimizer built over ``model``)."""
        stage = self.stages[index]
        return stage_runner(stage)(stage, model, self.loss, updates=updates, seed=self.config.seed, rank=self.rank,
                                   world_size=self.world_size,
                                   local_mode=self.world_size > 1 and self.config.distributed.mode == "local",
                                   on_nonfinite=self.config.on_nonfinite, precision=self.precision)

    def loader(self, dataset: Dataset, index: int, epoch: int, start: int, stop: int):
        """Batches ``start`` to ``stop`` of stage ``index``'s order in ``epoch``."""
        stage = self.stages[index]
        order = EpochOrder(len(dataset), seed_of(self.config.seed, "order", index, epoch), start * stage.batch_size,
                           stop * stage.batch_size, rank=self.rank, world=self.world_size)
        return epoch_loader(dataset, order, stage.batch_size, num_workers=self.config.data.num_workers,
                            worker_seed=seed_of(self.config.seed, "workers", epoch),
                            pin_memory=self.device.type == "cuda")

    # ---- the run ------------------------------------------------------------------------------
    def fit(self) -> dict[str, dict[str, float]]:
        """Train (or resume) and evaluate; returns the results written to results.json.

        The folder is checked (config, stored configs, digests) and the data and model are built
        before anything is written, so a refused start leaves no trace; one process at a time
        trains a folder (its lock), and a second is refused."""
        self.run.check(self.config)
        if self.rank != 0:
            with deterministic_algorithms(self.config.deterministic):
                return self._fit()
        self._claimed = False
        with self.run.lock() as created, deterministic_algorithms(self.config.deterministic):
            try:
                return self._fit()
            except BaseException:
                # A start that failed before it wrote anything, in a folder its lock created: no trace.
                # Decided under the lock: a run refused the lock removes nothing.
                if created and not self._claimed and self.run.path.is_dir():
                    shutil.rmtree(self.run.path, ignore_errors=True)
                raise

    def _finished_results(self) -> dict[str, dict[str, float]] | None:
        """A finished folder's results, verified; None where only the final files need rewriting
        (damaged beside a final checkpoint, which this run then re-evaluates)."""
        weights_intact = False
        try:
            self.run.verify_weights(self.config)
            weights_intact = True
            results = self.run.read_results()
            self.run.restore_config()  # a deleted config.yaml: the weights' (just checked to be this config's)
            return results
        except DamagedFileError as error:
            checkpoint = self.run.load_checkpoint()
            if checkpoint is None and weights_intact:  # results.json damaged, the weights intact: scored again
                return self._rescore(f"{error}")
            if checkpoint is None or checkpoint["progress"]["stage"] < len(self.stages):
                raise
            logger.warning("%s; writing the final files again from %s", error, self.run.checkpoint)
            return None

    def _fit(self) -> dict[str, dict[str, float]]:
        if self.run.weights.is_file() and not self.run.results.is_file() and not self.run.checkpoint.is_file():
            return self._rescore()  # finished (keep_checkpoint=false), its results.json deleted
        if self.run.finished:
            results = self._finished_results()
            if results is not None:
                return results
        checkpoint = self.run.load_checkpoint()
        if checkpoint is not None:
            self.run.check_saved(checkpoint.get("config"), self.config, self.run.checkpoint)
            if self.rank == 0:  # rows lost or changed: refused before anything is written
                self.run.verify_metrics(checkpoint["metrics_lines"], checkpoint.get("metrics_digest"))
        seed_everything(self.config.seed)
        train_data = create_train_dataset(self.config) if checkpoint is None or \
            checkpoint["progress"]["stage"] < len(self.stages) else None
        start = checkpoint["progress"]["stage"] if checkpoint is not None else 0
        for index in range(start, len(self.stages)):
            self._updates_per_epoch(index, train_data)  # a stage that cannot train: refused now
        init_depth = self.config.model.init_depth
        if init_depth is None and checkpoint is None:  # a resumed run loads its weights instead
            init_depth = min(max(median_depth(train_data), self.config.model.min_depth * 1.01),
                             self.config.model.max_depth * 0.99)
        model = build_model(self.config, init_depth).to(self.device)
        self._dry_run(model)
        if not any(p.requires_grad for p in model.parameters()):  # an own model's: DepthNet's always train
            raise ConfigError(f"Invalid {model_key(self.config)}: its model has no trainable parameters (nothing to "
                              "train)")
        if self.rank == 0:
            self.run.write_config(self.config)
            self.run.record_machine({**machine_info(self.device), "resumed": checkpoint is not None,
                                     "precision": self.config.precision, "bf16_native": bf16_native(self.device),
                                     "compile": self.config.model.compile})
        self._claimed = True
        if self.config.model.compile:  # compiled lazily, at the first forward pass (its time is logged)
            self.compiled = torch.compile(model)
        position = _position(0)
        if checkpoint is not None:
            model.load_state_dict(checkpoint["model"])
            position = dict(checkpoint["progress"])
            torch.set_rng_state(checkpoint["rng"])
            if checkpoint.get("cuda_rng") is not None and self.device.type == "cuda":
                torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
            if self.rank == 0:
                self.run.truncate_metrics(checkpoint["metrics_lines"], checkpoint.get("metrics_digest"))
        elif self.run.metrics.exists() and self.rank == 0:
            self.run.truncate_metrics(0)  # rows of a run killed before its first checkpoint
        self.logger = MetricsLogger(self.run, rank=self.rank)
        try:
            for index in range(position["stage"], len(self.stages)):
                resumed = checkpoint if checkpoint is not None and position["stage"] == index else None
                self._run_stage(index, model, train_data, position if resumed else _position(index), resumed)
        except FloatingPointError:  # diverged: its rows (NaN as null) stay for a look; a resume drops them
            self.logger.flush()
            raise
        self._save_checkpoint(model, _position(len(self.stages)))
        if self.rank == 0:  # the ranks hold the same weights: one evaluates and writes
            share = self._skipped_share()  # barely trained weights: refused before they are scored
            results = self.evaluate(self._compiled(model), self.config, progress=self.progress)
            self.run.write_weights(model, self.config)
            self.run.write_results(_with_skipped(results, share))
            if not self.config.keep_checkpoint:
                self.run.checkpoint.unlink(missing_ok=True)
        self.logger.close()
        if self.world_size > 1:
            torch.distributed.barrier()
        return self.run.read_results()

    def _rescore(self, why: str | None = None) -> dict[str, dict[str, float]]:
        """A finished run's results.json scored again from its model.safetensors (digest and stored
        config checked against this config), where no checkpoint was kept and results.json is
        missing or (``why``) damaged: nothing trains."""
        self.run.verify_weights(self.config)
        self.run.restore_config()
        if self.rank == 0:
            logger.warning("%s: scoring its %s again (its digest and config match); nothing is trained",
                           why or f"{self.run.path} holds no {self.run.results.name}", self.run.weights.name)
            model = load_weights(build_model(self.config), self.run.weights).to(self.device)
            results = self.evaluate(model, self.config, progress=self.progress)
            self.run.write_results(_with_skipped(results, self._skipped_share()))
        if self.world_size > 1:
            torch.distributed.barrier()
        return self.run.read_results()

    def _skipped_share(self) -> float:
        """The share of the run's updates skipped for non-finite values (metrics.jsonl's rows);
        SkippedUpdatesError above MAX_SKIPPED_SHARE."""
        skipped, attempted = self.run.skipped_share()
        share = skipped / attempted if attempted else 0.0
        if share > MAX_SKIPPED_SHARE:
            raise SkippedUpdatesError(
                f"{self.config.recipe}: {skipped} of {attempted} updates were skipped (non-finite values; "
                f"on_nonfinite=skip), more than {MAX_SKIPPED_SHARE:.0%}: the weights are barely trained and are not "
                f"scored ({self.run.metrics.name} marks them); lower the learning rates (meta.inner_lr, "
                "meta.meta_lr, train.lr) or check the training data")
        return share

    def _save_checkpoint(self, model: nn.Module, position: dict, runner: StageRunner | None = None) -> None:
        lines = self.logger.flush()
        if self.rank != 0:
            return
        stage_state = runner.state_dict() if runner is not None else \
            {"optimizer": None, "scheduler": None, "augment_rng": None, "scaler": None}
        self.run.save_checkpoint({
            "model": model.state_dict(),
            **stage_state,
            "progress": position,
            "rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if self.device.type == "cuda" else None,
            "metrics_lines": lines,
            "metrics_digest": self.run.metrics_digest(),  # of those rows: a resume checks them
            "config": config_to_yaml(self.config),  # the folder's identity travels with its state
        })

    def _updates_per_epoch(self, index: int, dataset: Dataset) -> int:
        stage = self.stages[index]
        batches = len(dataset) // self.world_size // stage.batch_size
        updates = batches // stage.batches_per_update
        if stage.epochs and updates == 0:
            section = stage.section
            raise ConfigError(f"Stage {stage.name}: {len(dataset)} training images make no full update "
                              f"({stage.batches_per_update} batch(es) of {section}.batch_size={stage.batch_size} "
                              f"on each of {self.world_size} process(es)); lower {section}.batch_size or raise "
                              "data.train_limit")
        return updates

    def _dry_run(self, model: nn.Module) -> None:
        """One image through the model (eval mode, no grad: no state changes), so an encoder that
        cannot take ``data.size`` is a config error before the folder is written."""
        was_training = model.training
        model.eval()
        try:
            with torch.no_grad():
                depth = model(torch.zeros(1, 3, *self.config.data.size, device=self.device))
        except (AssertionError, RuntimeError, ValueError) as error:
            message = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise ConfigError(f"{model_key(self.config)} cannot take data.size="
                              f"{list(self.config.data.size)}: {message[:200]}") from None
        finally:
            model.train(was_training)
        wanted = (1, 1, *self.config.data.size)
        if not isinstance(depth, Tensor) or tuple(depth.shape) != wanted:  # the loss compares it to depth maps
            got = tuple(depth.shape) if isinstance(depth, Tensor) else type(depth).__name__
            raise ConfigError(f"{model_key(self.config)} maps a 1×3×H×W image to {got}, not depth shaped {wanted}")
        if bool((depth <= 0).any()):  # scored, it would be clamped to a constant: refused before training
            raise ConfigError(f"{model_key(self.config)} predicts depth ≤ 0 for a black image (down to "
                              f"{float(depth.min()):.3g} m): depth is positive metres (an own model ends in e.g. a "
                              "softplus or a sigmoid range; docs/models.md)")

    def _run_stage(self, index: int, model: nn.Module, dataset: Dataset, position: dict,
                   checkpoint: dict[str, Any] | None) -> None:
        stage = self.stages[index]
        updates_per_epoch = self._updates_per_epoch(index, dataset)
        runner = self.runner(index, model, updates_per_epoch * stage.epochs)
        # A checkpoint of a stage boundary holds no optimizer state: the stage starts afresh there.
        if checkpoint is not None and checkpoint["optimizer"] is not None:
            runner.load_state_dict(checkpoint)
        model.train()
        net = self._wrap(model, runner)
        bar = tqdm(total=updates_per_epoch * stage.epochs,
                   initial=position["epoch"] * updates_per_epoch + position["update"],
                   desc=f"{self.config.recipe}: {stage.name}", unit="update", leave=False,
                   disable=True if self.rank != 0 else bars_disabled(self.progress))
        since_checkpoint = 0
        # Off a terminal (nohup, Slurm) tqdm hides itself: a plain line per epoch instead.
        lines = self.rank == 0 and self.progress is None and not sys.stderr.isatty()
        began, first_epoch = time.monotonic(), position["epoch"]
        compiling = self.config.model.compile and self.rank == 0 and index == position["stage"]  # once a process
        for epoch in range(position["epoch"], stage.epochs):
            start = position["update"] if epoch == position["epoch"] else 0
            epoch_losses: list[float] = []
            loader = self.loader(dataset, index, epoch, start * stage.batches_per_update,
                                 updates_per_epoch * stage.batches_per_update)
            # A row per update attempt, skipped ones included: the position counts batches consumed.
            for update, row in enumerate(_batch_errors_named(runner.updates(net, loader), stage, self.config),
                                         start + 1):
                runner.end_update()
                if compiling:
                    logger.info("%s: model.compile: the first update of stage %s took %.1f s, compiling included",
                                self.config.recipe, stage.name, time.monotonic() - began)
                    compiling = False
                position = _position(index, epoch, update, position["step"] + stage.steps_per_update)
                self.logger.log({"stage": stage.name, "epoch": epoch, "step": position["step"], **row})
                bar.update()
                bar.set_postfix(loss=f"{row['loss']:.4f}", refresh=False)
                epoch_losses.append(row["loss"])
                since_checkpoint += stage.steps_per_update
                if since_checkpoint >= self.config.checkpoint_every:
                    self._save_checkpoint(model, position, runner)
                    since_checkpoint = 0
            position = _position(index, epoch + 1, 0, position["step"])
            if lines:
                elapsed = time.monotonic() - began
                eta = elapsed / (epoch + 1 - first_epoch) * (stage.epochs - epoch - 1)
                loss = sum(epoch_losses) / len(epoch_losses) if epoch_losses else float("nan")
                logger.info("%s: %s epoch %d/%d, loss %.4f, %d update(s) skipped, %.0f s elapsed, ETA %.0f s",
                            self.config.recipe, stage.name, epoch + 1, stage.epochs, loss, _skipped(runner), elapsed,
                            eta)
            if stage.evaluated and self.config.eval_every and (epoch + 1) % self.config.eval_every == 0:
                self.logger.log({"stage": "eval", "epoch": epoch, "step": position["step"],
                                 **{f"{k}/{name}": v for name, m in self.evaluate(self._compiled(model), self.config,
                                                                                  progress=False).items()
                                    for k, v in m.items()}})
                model.train()
        bar.close()
        if runner.overflows and self.rank == 0:
            logger.info("%s: stage %s: %d fp16 step(s) overflowed and were retried at a lower loss scale "
                        "(no update skipped)", self.config.recipe, stage.name, runner.overflows)
        if _skipped(runner) and self.rank == 0:
            logger.warning("%s: stage %s skipped %d of its %d updates (non-finite values; on_nonfinite=skip); "
                           "metrics.jsonl marks them \"skipped\": true", self.config.recipe, stage.name,
                           _skipped(runner), updates_per_epoch * stage.epochs)
        self._save_checkpoint(model, _position(index + 1))

    def _compiled(self, model: nn.Module) -> nn.Module:
        """The network that runs: ``model``, or its torch.compile'd form (``model.compile``)."""
        return model if self.compiled is None else self.compiled

    def _wrap(self, model: nn.Module, runner: StageRunner) -> nn.Module:
        """DDP (gradients all-reduced at every step) where the stage is synced; else the model
        (each compiled with ``model.compile``)."""
        if not runner.synced:
            return self._compiled(model)
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        ddp = DistributedDataParallel(model, device_ids=device_ids)
        return torch.compile(ddp) if self.config.model.compile else ddp


def _with_skipped(results: dict[str, dict[str, Any]], share: float) -> dict[str, dict[str, Any]]:
    """``results`` with the share of skipped updates under every test set (`SKIPPED_FIELD`)."""
    return {name: {**metrics, SKIPPED_FIELD: share} for name, metrics in results.items()}


def _skipped(runner: StageRunner) -> int:
    """The stage's updates skipped so far (resumed runs included: the count is in the checkpoint)."""
    return getattr(runner.optimizer, "skipped_steps", 0)
