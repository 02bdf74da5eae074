"""The one trainer every recipe runs on: stages, checkpoints, logs, evaluation.

A recipe is a list of :class:`Stage` (``meta``, ``pretrain``, ``supervised``); the trainer runs
them in order on one DepthNet, each with its optimizer from the library (``ReptileOptimizer``,
``GradientAccumulation``, first-order MAML, or plain AdamW/Adam/SGD), and writes the run folder:

* ``config.yaml``: the resolved config, recipe name included;
* ``metrics.jsonl``: a row per optimizer update (``stage``, ``epoch``, ``step``, ``loss``, …),
  appended at every checkpoint;
* ``checkpoint.pt``: written atomically every ``checkpoint_every`` optimizer steps (at the next
  update boundary) with the model, the optimizer and scheduler states, the RNG states and the
  position in the data (stage, epoch, batch), so the same command resumes a killed run and ends
  bit-identical to an uninterrupted one;
* ``model.safetensors`` and ``results.json`` when the run is finished.

The data order of every epoch is a permutation drawn from (seed, stage, epoch), so resuming
needs only the position: no loader state is saved.
"""

from __future__ import annotations

import json
import os
import random
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler

from reptile_opt import FineGrainedTasks, GradientAccumulation, ReptileOptimizer

from .losses import DepthLoss
from .models import DepthNet
from .protocols import evaluate_all
from .recipes.config import ConfigError, RecipeConfig, StageConfig, config_to_yaml, load_config
from .recipes.stage import Stage

__all__ = ["Stage", "Trainer", "RunFolder", "resolve_device", "create_train_dataset", "build_model"]


class RunFolder:
    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.config = self.path / "config.yaml"
        self.metrics = self.path / "metrics.jsonl"
        self.checkpoint = self.path / "checkpoint.pt"
        self.results = self.path / "results.json"
        self.weights = self.path / "model.safetensors"

    @property
    def finished(self) -> bool:
        return self.results.is_file() and self.weights.is_file()

    def read_metrics(self) -> list[dict]:
        if not self.metrics.is_file():
            return []
        return [json.loads(line) for line in self.metrics.read_text().splitlines() if line.strip()]


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary file in the same folder, then rename: never a torn file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"Invalid device: {name!r} (valid: auto, cpu, cuda, cuda:N, mps)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name} asked for, but CUDA is not available here")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device={name} asked for, but MPS is not available here")
    return device


def quiet(progress: bool | None) -> bool | None:
    """tqdm's ``disable``: ``None`` (the default) hides bars when stderr is not a terminal."""
    return None if progress is None else not progress


def init_distributed(device: str) -> tuple[int, int]:
    """(rank, world size): joins the process group torchrun describes (WORLD_SIZE > 1) if needed."""
    import torch.distributed as dist

    if not dist.is_initialized():
        if int(os.environ.get("WORLD_SIZE", 1)) <= 1:
            return 0, 1
        cuda = device.startswith("cuda") or device == "auto" and torch.cuda.is_available()
        dist.init_process_group("nccl" if cuda else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _seed_of(*keys: Any) -> int:
    return zlib.crc32("/".join(map(str, keys)).encode())


def seed_everything(seed: int, deterministic: bool) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")


def _dataset_kwargs(config: RecipeConfig, name: str) -> dict[str, Any]:
    kwargs = dict(config.data.options.get(name, {}))
    if name.startswith("synthetic/"):
        kwargs.setdefault("size", tuple(config.data.size))
        kwargs.setdefault("seed", 0)  # the dataset's own seed, not the run's: data stay fixed
    return kwargs


def _limit(dataset: Dataset, limit: int | None) -> Dataset:
    if limit is None or limit >= len(dataset):
        return dataset
    return torch.utils.data.Subset(dataset, range(limit))


def create_train_dataset(config: RecipeConfig) -> Dataset:
    from .data import create_dataset
    from .data.transforms import Resize

    name = config.data.train
    kwargs = _dataset_kwargs(config, name)
    if not name.startswith("synthetic/"):
        kwargs.setdefault("transform", Resize(tuple(config.data.size)))
    if name == "hypersim":  # the paper's ~67K training images are Hypersim's train + val partitions
        dataset: Dataset = ConcatDataset([create_dataset(name, split, **kwargs) for split in ("train", "val")])
    else:
        dataset = create_dataset(name, "train", **kwargs)
    return _limit(dataset, config.data.train_limit)


def create_test_dataset(config: RecipeConfig, name: str) -> Dataset:
    from .data import create_dataset

    # Real test sets keep their native resolution: the prediction is resized to the ground truth.
    split = config.data.test_split
    return _limit(create_dataset(name, split, **_dataset_kwargs(config, name)), config.data.test_limit)


def median_depth(dataset: Dataset, samples: int = 256) -> float:
    """The median valid depth over ``samples`` images of a fixed permutation (no global RNG)."""
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0))[:samples]
    depths = [dataset[i]["depth"][dataset[i]["valid"]] for i in order.tolist()]
    return float(torch.cat(depths).median())


def build_model(config: RecipeConfig, init_depth: float | None = None) -> DepthNet:
    """The run's DepthNet; ``init_depth`` (metres) overrides ``model.init_depth``."""
    init_depth = config.model.init_depth if init_depth is None else init_depth
    return DepthNet(config.model.encoder, pretrained=config.model.pretrained,
                    pretrained_path=config.model.pretrained_path, min_depth=config.model.min_depth,
                    max_depth=config.model.max_depth, init_depth=init_depth,
                    layer_scale_init=config.model.layer_scale_init)


class EpochOrder(Sampler[int]):
    """A permutation drawn from ``seed``, served from ``start`` to ``stop`` (resuming mid-epoch).

    Under torch.distributed each of ``world`` ranks takes every ``world``-th index of it
    (DistributedSampler's sharding, without padding), so the epoch seeds the order as
    ``set_epoch`` would.
    """

    def __init__(self, n: int, seed: int, start: int = 0, stop: int | None = None, *, rank: int = 0,
                 world: int = 1) -> None:
        order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
        self.order = order[rank::world][: n // world][start:stop].tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.order)

    def __len__(self) -> int:
        return len(self.order)


def _seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32  # DataLoader seeds each worker from its generator
    random.seed(seed)
    np.random.seed(seed)


def _collate(items: list[dict]) -> dict:
    return {key: torch.stack([item[key] for item in items]) for key in ("image", "depth", "valid", "intrinsics")}


def _inner_optimizer(params, settings: StageConfig) -> torch.optim.Optimizer:
    if settings.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)
    if settings.optimizer == "adam":
        return torch.optim.Adam(params, lr=settings.lr, weight_decay=settings.weight_decay)
    return torch.optim.SGD(params, lr=settings.lr, weight_decay=settings.weight_decay)


class Trainer:
    """Runs a recipe's stages into a run folder (see the module docstring)."""

    def __init__(self, config: RecipeConfig, stages: list[Stage], out: str | os.PathLike, *,
                 progress: bool | None = None) -> None:
        self.config, self.stages, self.run = config, stages, RunFolder(out)
        self.progress = progress
        self.rank, self.world_size = init_distributed(config.device)
        self.device = resolve_device(config.device)
        if self.world_size > 1 and self.device.type == "cuda":
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        self.loss_fn = DepthLoss(config.loss.smoothness_weight)
        self._rows: list[dict] = []
        self._tensorboard = None

    # ---- run folder -------------------------------------------------------------------
    def _check_folder(self) -> None:
        """Refuse a folder that holds another run (another recipe, or another config)."""
        if not self.run.config.is_file():
            return
        saved = load_config(self.run.config)
        if saved.recipe != self.config.recipe:
            raise ConfigError(f"{self.run.path} holds a run of recipe {saved.recipe!r}, not "
                              f"{self.config.recipe!r}; choose another --out")
        if config_to_yaml(saved) != config_to_yaml(self.config):
            raise ConfigError(f"{self.run.path} holds a run of {saved.recipe} with another config; "
                              "rerun with the same overrides or choose another --out")

    def _log(self, row: dict) -> None:
        self._rows.append(row)
        if self._tensorboard is not None and "loss" in row:
            self._tensorboard.add_scalar(f"{row['stage']}/loss", row["loss"], row["step"])

    def _flush_rows(self) -> int:
        """Append the pending rows (rank 0 only); the rows in the file."""
        rows, self._rows = self._rows, []
        if self.rank != 0:
            return 0
        if rows:
            with open(self.run.metrics, "a") as f:
                f.writelines(json.dumps(r) + "\n" for r in rows)
                f.flush()
                os.fsync(f.fileno())
        return len(self.run.read_metrics())

    def _truncate_metrics(self, lines: int) -> None:
        """Drop rows a killed run logged after its last checkpoint (they are logged again)."""
        rows = self.run.read_metrics()[:lines]
        atomic_write(self.run.metrics, lambda p: p.write_text("".join(json.dumps(r) + "\n" for r in rows)))

    def _save_checkpoint(self, model: nn.Module, progress: dict, optimizer=None, scheduler=None,
                         augment_rng: torch.Generator | None = None) -> None:
        lines = self._flush_rows()
        if self.rank != 0:
            return
        state = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "progress": progress,
            "rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if self.device.type == "cuda" else None,
            "augment_rng": augment_rng.get_state() if augment_rng is not None else None,
            "metrics_lines": lines,
        }
        atomic_write(self.run.checkpoint, lambda p: torch.save(state, p))

    # ---- the run ----------------------------------------------------------------------
    def fit(self) -> dict[str, dict[str, float]]:
        """Train (or resume) and evaluate; returns the results written to results.json."""
        self._check_folder()
        if self.run.finished:
            return json.loads(self.run.results.read_text())
        checkpoint = torch.load(self.run.checkpoint, map_location="cpu", weights_only=True) \
            if self.run.checkpoint.is_file() else None
        self.run.path.mkdir(parents=True, exist_ok=True)
        if self.rank == 0 and not self.run.config.is_file():
            atomic_write(self.run.config, lambda p: p.write_text(config_to_yaml(self.config)))
        seed_everything(self.config.seed, self.config.deterministic)
        train_data = create_train_dataset(self.config) if checkpoint is None or \
            checkpoint["progress"]["stage"] < len(self.stages) else None
        init_depth = self.config.model.init_depth
        if init_depth is None and checkpoint is None:  # a resumed run loads its weights instead
            init_depth = min(max(median_depth(train_data), self.config.model.min_depth * 1.01),
                             self.config.model.max_depth * 0.99)
        model = build_model(self.config, init_depth).to(self.device)
        progress = {"stage": 0, "epoch": 0, "update": 0, "step": 0}
        if checkpoint is not None:
            model.load_state_dict(checkpoint["model"])
            progress = dict(checkpoint["progress"])
            torch.set_rng_state(checkpoint["rng"])
            if checkpoint.get("cuda_rng") is not None and self.device.type == "cuda":
                torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
            if self.rank == 0:
                self._truncate_metrics(checkpoint["metrics_lines"])
        elif self.run.metrics.exists() and self.rank == 0:
            self.run.metrics.unlink()  # rows of a run killed before its first checkpoint
        self._open_tensorboard()
        for index in range(progress["stage"], len(self.stages)):
            resume = checkpoint if checkpoint is not None and checkpoint["progress"]["stage"] == index else None
            self._run_stage(index, model, train_data, progress if resume else
                            {"stage": index, "epoch": 0, "update": 0, "step": 0}, resume)
        self._save_checkpoint(model, {"stage": len(self.stages), "epoch": 0, "update": 0, "step": 0})
        if self.rank == 0:  # the ranks hold the same weights: one evaluates and writes
            from safetensors.torch import save_file

            results = evaluate_all(model, self.config, progress=self.progress)
            weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
            atomic_write(self.run.weights, lambda p: save_file(weights, str(p)))
            atomic_write(self.run.results, lambda p: p.write_text(json.dumps(results, indent=2)))
        if self._tensorboard is not None:
            self._tensorboard.close()
        if self.world_size > 1:
            torch.distributed.barrier()
        return json.loads(self.run.results.read_text())

    def _open_tensorboard(self) -> None:
        if self.rank != 0:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # TensorBoard is optional
            return
        self._tensorboard = SummaryWriter(str(self.run.path / "tensorboard"))

    def _loader(self, dataset: Dataset, stage_index: int, stage: Stage, epoch: int, start: int, stop: int
                ) -> DataLoader:
        """Batches ``start`` to ``stop`` of the epoch's order (whole updates only)."""
        order = EpochOrder(len(dataset), _seed_of(self.config.seed, "order", stage_index, epoch),
                           start * stage.batch_size, stop * stage.batch_size, rank=self.rank, world=self.world_size)
        workers = self.config.data.num_workers
        return DataLoader(dataset, batch_size=stage.batch_size, sampler=order, drop_last=True,
                          num_workers=workers, collate_fn=_collate, worker_init_fn=_seed_worker,
                          generator=torch.Generator().manual_seed(_seed_of(self.config.seed, "workers", epoch)),
                          persistent_workers=False, pin_memory=self.device.type == "cuda")

    def _make_optimizer(self, model: nn.Module, stage: Stage, updates: int):
        """The stage's optimizer and LR scheduler (stepped once per update)."""
        params = [p for p in model.parameters() if p.requires_grad]
        settings = stage.settings
        if stage.kind == "reptile":
            inner = torch.optim.SGD(params, lr=settings.inner_lr)  # eq. 1: plain SGD inner steps
            local = {"process_group": torch.distributed.group.WORLD} if self._local_mode(stage) else {}
            return ReptileOptimizer(inner, settings.inner_steps, meta_lr=settings.meta_lr, **local), None
        if stage.kind == "fomaml":
            from .recipes.maml import FirstOrderMAML

            return FirstOrderMAML(params, settings.inner_steps, settings.inner_lr, settings.meta_lr), None
        optimizer = _inner_optimizer(params, settings)
        scheduler = None
        if settings.schedule == "cosine":
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(updates, 1),
                                                                   eta_min=settings.min_lr)
        if settings.accumulation_steps > 1:
            optimizer = GradientAccumulation(optimizer, settings.accumulation_steps)
        return optimizer, scheduler

    def _augment(self, stage: Stage):
        if stage.kind == "reptile" and stage.settings.augment:
            from .data.transforms import TaskAugmentation

            generator = torch.Generator().manual_seed(_seed_of(self.config.seed, "augment", self.rank))
            return TaskAugmentation(generator=generator), generator
        return None, None

    def _run_stage(self, index: int, model: nn.Module, dataset: Dataset, progress: dict,
                   checkpoint: dict | None) -> None:
        from tqdm.auto import tqdm

        stage = self.stages[index]
        batches = len(dataset) // self.world_size // stage.batch_size
        updates_per_epoch = batches // stage.batches_per_update
        if stage.epochs and updates_per_epoch == 0:
            raise ConfigError(f"Stage {stage.name}: {len(dataset)} training images make no full update "
                              f"({stage.batches_per_update} batch(es) of {stage.batch_size} on each of "
                              f"{self.world_size} process(es)); lower the batch size or raise data.train_limit")
        optimizer, scheduler = self._make_optimizer(model, stage, updates_per_epoch * stage.epochs)
        augment, augment_rng = self._augment(stage)
        if checkpoint is not None:
            optimizer.load_state_dict(checkpoint["optimizer"])
            if scheduler is not None:
                scheduler.load_state_dict(checkpoint["scheduler"])
            if augment_rng is not None:
                augment_rng.set_state(checkpoint["augment_rng"])
        model.train()
        net = self._wrap(model, stage)
        total = updates_per_epoch * stage.epochs
        bar = tqdm(total=total, initial=progress["epoch"] * updates_per_epoch + progress["update"],
                   desc=f"{self.config.recipe}: {stage.name}", unit="update", leave=False,
                   disable=True if self.rank != 0 else quiet(self.progress))
        since_checkpoint = 0
        for epoch in range(progress["epoch"], stage.epochs):
            start = progress["update"] if epoch == progress["epoch"] else 0
            loader = self._loader(dataset, index, stage, epoch, start * stage.batches_per_update,
                                  updates_per_epoch * stage.batches_per_update)
            for update, row in enumerate(self._updates(stage, net, optimizer, loader, augment), start + 1):
                if scheduler is not None:
                    scheduler.step()
                progress = {"stage": index, "epoch": epoch, "update": update,
                            "step": progress["step"] + stage.steps_per_update}
                self._log({"stage": stage.name, "epoch": epoch, "step": progress["step"], **row})
                bar.update()
                bar.set_postfix(loss=f"{row['loss']:.4f}", refresh=False)
                since_checkpoint += stage.steps_per_update
                if since_checkpoint >= self.config.checkpoint_every:
                    self._save_checkpoint(model, progress, optimizer, scheduler, augment_rng)
                    since_checkpoint = 0
            progress = {"stage": index, "epoch": epoch + 1, "update": 0, "step": progress["step"]}
            if stage.name == "supervised" and self.config.eval_every and (epoch + 1) % self.config.eval_every == 0:
                self._log({"stage": "eval", "epoch": epoch, "step": progress["step"],
                           **{f"{k}/{name}": v for name, m in evaluate_all(model, self.config, progress=False).items()
                              for k, v in m.items()}})
                model.train()
        bar.close()
        self._save_checkpoint(model, {"stage": index + 1, "epoch": 0, "update": 0, "step": 0})

    def _local_mode(self, stage: Stage) -> bool:
        return self.world_size > 1 and stage.kind == "reptile" and self.config.distributed.mode == "local"

    def _wrap(self, model: nn.Module, stage: Stage) -> nn.Module:
        """DDP (gradients all-reduced at every step) unless the stage is single-process or local-mode
        Reptile, whose ranks explore alone and average θᴸ at the meta step."""
        if self.world_size == 1 or self._local_mode(stage):
            return model
        from torch.nn.parallel import DistributedDataParallel

        device_ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=device_ids)

    def _loss(self, model: nn.Module, batch: dict) -> Tensor:
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        return self.loss_fn(model(batch["image"]), batch["depth"], batch["valid"], batch["image"])

    def _updates(self, stage: Stage, model: nn.Module, optimizer, loader: DataLoader, augment) -> Iterator[dict]:
        """Run the stage's updates over ``loader``, yielding each one's logged values."""
        if stage.kind == "supervised":
            losses: list[float] = []
            for batch in loader:
                optimizer.zero_grad()
                loss = self._loss(model, batch)
                loss.backward()
                optimizer.step()
                losses.append(loss.item())
                if len(losses) == stage.batches_per_update:
                    yield {"loss": sum(losses) / len(losses), "lr": optimizer.param_groups[0]["lr"]}
                    losses = []
        elif stage.kind == "reptile":
            yield from self._reptile_updates(stage, model, optimizer, loader, augment)
        else:
            for batch in loader:
                yield optimizer.step(model, lambda b: self._loss(model, b), batch)

    def _reptile_updates(self, stage: Stage, model: nn.Module, optimizer: ReptileOptimizer,
                         loader: DataLoader, augment) -> Iterator[dict]:
        buffers = None
        losses: list[float] = []
        for batch in FineGrainedTasks(loader, stage.settings.inner_steps, stage.settings.mode, augment):
            if stage.settings.discard_bn_stats and not losses:
                buffers = [b.detach().clone() for b in model.buffers()]
            done = optimizer.meta_step_count
            optimizer.zero_grad()
            loss = self._loss(model, batch)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
            if optimizer.meta_step_count > done:
                if buffers is not None:  # the authors discard the inner trajectory's BN statistics
                    with torch.no_grad():
                        for b, saved in zip(model.buffers(), buffers):
                            b.copy_(saved)
                yield {"loss": sum(losses) / len(losses), "loss_first": losses[0], "loss_last": losses[-1]}
                losses = []


def load_weights(model: nn.Module, path: str | os.PathLike) -> nn.Module:
    """Load ``model.safetensors``, a ``checkpoint.pt`` (its ``"model"``) or a saved state_dict."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Weights file not found: {path}")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
            state = state.get("model", state) if isinstance(state, dict) else state
        model.load_state_dict(state)
    except Exception as error:  # truncated, foreign, or another encoder's weights
        raise ValueError(f"Could not load weights from {path}: {str(error).splitlines()[0]}") from None
    return model


def run_weights(run: str | os.PathLike) -> Path:
    """The weights of a run folder: the final ``model.safetensors``, else the latest checkpoint."""
    folder = RunFolder(run)
    for path in (folder.weights, folder.checkpoint):
        if path.is_file():
            return path
    raise FileNotFoundError(f"{folder.path} holds neither model.safetensors nor checkpoint.pt")
