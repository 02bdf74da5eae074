"""One object per stage kind: its optimizer, its update loop and its step counts.

A recipe's `Stage` is data (a name, a kind, epochs, settings);
`stage_runner` gives the object that trains it: `SupervisedStage` (AdamW/Adam/SGD,
an LR schedule, gradient accumulation), `ReptileStage` (``ReptileOptimizer`` over
``FineGrainedTasks``) or `FirstOrderMAMLStage` (``FirstOrderMAML`` on support/query
halves of each batch). Each yields one logged row per update attempt, with ``skipped`` true
where ``on_nonfinite=skip`` dropped it (its batches are consumed all the same, so the trainer's
position in the data counts rows); the trainer around them is the same for all.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from reptile_opt import (
    FineGrainedTasks,
    FirstOrderMAML,
    GradientAccumulation,
    NonFiniteError,
    ReptileOptimizer,
    StepOutcome,
)
from reptile_opt.func import split_support_query

from ..data.transforms import TaskAugmentation
from ..recipes.stage import Stage
from .runtime import Precision, seed_of

__all__ = ["DivergedError", "StageRunner", "SupervisedStage", "ReptileStage", "FirstOrderMAMLStage", "STAGE_RUNNERS",
           "stage_runner"]

class DivergedError(FloatingPointError):
    """A supervised stage met a non-finite loss or gradient (``on_nonfinite="raise"``)."""


LossFn = Callable[[nn.Module, dict], Tensor]  # (model, batch on the CPU) -> the mean loss
FP32 = Precision("fp32", "cpu", None)
# fp16: a step whose scaled gradients overflow is retried at the halved scale, at most this often
# (2⁻¹⁶ of the scale it began at) before the optimizer's non-finite policy gets it as it is.
MAX_OVERFLOW_RETRIES = 16


class StageRunner(ABC):
    """Trains one `Stage`: ``updates(model, batches)`` yields a row per update.

    A subclass builds its optimizer (``_optimizer``, and ``scheduler``/``augment_rng`` if it has
    them) and runs its update loop (``updates``); checkpointing, DDP and the LR schedule's steps
    are common to all."""

    kind: ClassVar[str]  # a name in depth_recipes.recipes.STAGE_KINDS, whose counts it trains by

    def __init__(self, stage: Stage, model: nn.Module, loss: LossFn, *, updates: int, seed: int, rank: int = 0,
                 world_size: int = 1, local_mode: bool = False, on_nonfinite: str = "raise",
                 precision: Precision = FP32) -> None:
        self.stage, self.loss, self.seed, self.on_nonfinite = stage, loss, seed, on_nonfinite
        self.precision = precision
        # fp16 scales the losses (its state is checkpointed); an overflow is retried, never an update skipped.
        self.scaler = torch.amp.GradScaler(precision.device_type) if precision.scaled else None
        self.overflows = 0  # fp16 steps retried at a lower scale, this process
        self.rank, self.world_size, self.local_mode = rank, world_size, local_mode
        self.model = model  # its buffers: what a skipped update puts back, with the weights
        self.scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
        self.augment_rng: torch.Generator | None = None
        self.optimizer = self._optimizer([p for p in model.parameters() if p.requires_grad], updates)

    # Step counts are the stage's (recipes compute-match on them before any training).
    @property
    def batches_per_update(self) -> int:
        return self.stage.batches_per_update

    @property
    def steps_per_update(self) -> int:
        return self.stage.steps_per_update

    @abstractmethod
    def _optimizer(self, params: list[Tensor], updates: int) -> torch.optim.Optimizer:
        """The stage's optimizer over the trainable ``params``, for ``updates`` updates in all."""

    @abstractmethod
    def updates(self, model: nn.Module, batches: Iterable[dict]) -> Iterator[dict]:
        """Train ``model`` on ``batches`` (whole updates), yielding each update's logged values."""

    def end_update(self) -> None:
        """After each update (its row logged with the lr it used): the LR schedule's step."""
        if self.scheduler is not None:
            self.scheduler.step()

    @property
    def synced(self) -> bool:
        """Whether the model trains under DDP (gradients all-reduced at every step)."""
        return self.world_size > 1

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint's stage entries: the optimizer's versioned state, the schedule's, the augmentation
        RNG's, the GradScaler's (fp16)."""
        return {"optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict() if self.scheduler is not None else None,
                "augment_rng": self.augment_rng.get_state() if self.augment_rng is not None else None,
                "scaler": self.scaler.state_dict() if self.scaler is not None else None}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None:
            self.scheduler.load_state_dict(state["scheduler"])
        if self.augment_rng is not None:
            self.augment_rng.set_state(state["augment_rng"])
        if self.scaler is not None and state.get("scaler") is not None:
            self.scaler.load_state_dict(state["scaler"])

    def forward_loss(self, model: nn.Module, batch: dict) -> Tensor:
        """The loss of ``batch`` (forward and loss under the run's autocast; fp32 weights)."""
        with self.precision.autocast():
            return self.loss(model, batch)

    def _backward(self, model: nn.Module, batch: dict, scale: Callable[[Tensor], Tensor]) -> Tensor:
        """One step's attempt (see ``optimizer_step``): gradients cleared, forward, loss, backward."""
        self.optimizer.zero_grad()
        loss = self.forward_loss(model, batch)
        scale(loss).backward()
        return loss

    def optimizer_step(self, attempt: Callable[[Callable[[Tensor], Tensor]], Tensor],
                       restart: Callable[[], None] | None = None) -> Tensor:
        """``attempt(scale)`` (the forward and backward passes, ``scale(loss).backward()``, and any
        steps before the last: returns the loss), then ``self.optimizer.step()``.

        With a GradScaler (fp16), ``scaler.step`` takes that step; when the scaled gradients of a
        finite loss overflow it does not, and the attempt runs again at the halved scale with the
        model's buffers put back (``restart`` resets what else the attempt counted), so an
        overflow is never a skipped update and the stage's step counts and data position hold. A
        non-finite loss, or an overflow still there after ``MAX_OVERFLOW_RETRIES``, is unscaled
        and given to the optimizer as it is: the wrapper's ``on_nonfinite`` policy decides.
        """
        if self.scaler is None:
            loss = attempt(lambda loss: loss)
            self.optimizer.step()
            return loss
        scaler = self.scaler
        buffers = [b.detach().clone() for b in self.model.buffers()]
        for _ in range(MAX_OVERFLOW_RETRIES):
            loss = attempt(scaler.scale)
            if not bool(loss.detach().isfinite().all()):
                break
            scale = scaler.get_scale()
            scaler.step(self.optimizer)
            scaler.update()
            if scaler.get_scale() >= scale:  # taken: the scale stays, or grows, after a step
                return loss
            self.overflows += 1
            with torch.no_grad():
                for b, saved in zip(self.model.buffers(), buffers, strict=True):
                    b.copy_(saved)
            if restart is not None:
                restart()
        else:
            loss = attempt(scaler.scale)
        scaler.unscale_(self.optimizer)
        self.optimizer.step()  # the wrapper's non-finite check sees the unscaled gradients
        scaler.update()
        return loss


def fused_if_supported(make: type[torch.optim.Optimizer], params: list[Tensor]) -> dict[str, bool]:
    """``{"fused": True}`` for Adam/AdamW on CPU or CUDA parameters, else ``{}``.

    The fused kernel updates each tensor in one pass instead of about ten elementwise ops: on a
    ResNet-18 DepthNet (48², batch 8, one CPU thread) AdamW's step falls from 61 to 18 ms and the
    training step from 218 to 171 ms (benchmarks/bench_adamw.py).
    """
    if make in (torch.optim.Adam, torch.optim.AdamW) and params and all(
            p.device.type in ("cpu", "cuda") and p.dtype in (torch.float32, torch.float64) for p in params):
        return {"fused": True}
    return {}


class SupervisedStage(StageRunner):
    """AdamW/Adam/SGD with an optional cosine schedule (stepped per update) and accumulation."""

    kind = "supervised"

    def _optimizer(self, params: list[Tensor], updates: int) -> torch.optim.Optimizer:
        settings = self.stage.settings
        make = {"adamw": torch.optim.AdamW, "adam": torch.optim.Adam, "sgd": torch.optim.SGD}[settings.optimizer]
        optimizer = make(params, lr=settings.lr, weight_decay=settings.weight_decay, **fused_if_supported(make, params))
        if settings.schedule == "cosine":  # on the inner optimizer: one step per update, not per batch
            self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(updates, 1),
                                                                        eta_min=settings.min_lr)
        # Always the wrapper, one micro-batch a window by default: its non-finite policy (a skipped
        # window discards its gradients and puts the buffers back) is the one every stage keeps.
        return GradientAccumulation(optimizer, settings.accumulation_steps, on_nonfinite=self.on_nonfinite,
                                    module=self.model)

    def updates(self, model: nn.Module, batches: Iterable[dict]) -> Iterator[dict]:
        optimizer = self.optimizer
        assert isinstance(optimizer, GradientAccumulation)
        window: list[dict] = []
        losses: list[float] = []

        def accumulate(scale: Callable[[Tensor], Tensor]) -> Tensor:
            """The window's micro-batches, all stepped (counted) but the last."""
            losses.clear()
            for i, batch in enumerate(window):
                optimizer.zero_grad()
                with optimizer.accumulate(model):  # under DDP: one all-reduce per update
                    loss = self.forward_loss(model, batch)
                    scale(loss).backward()
                losses.append(loss.item())
                if i < len(window) - 1:
                    optimizer.step()
            return loss

        for batch in batches:
            window.append(batch)
            if len(window) < self.batches_per_update:
                continue
            try:
                self.optimizer_step(accumulate, restart=optimizer.restart_window)
            except NonFiniteError as error:
                raise DivergedError(f"Stage {self.stage.name}: {str(error).split(': ', 1)[1]}. Lower the learning "
                                    "rate, or set on_nonfinite=skip to skip such updates") from None
            yield {"loss": sum(losses) / len(losses), "lr": optimizer.param_groups[0]["lr"],
                   "skipped": optimizer.last_outcome is StepOutcome.SKIPPED}
            window = []


class ReptileStage(StageRunner):
    """Eq. 1–2: L plain-SGD inner steps per meta-iteration over fine-grained tasks, then the meta step.

    Each row carries ``loss`` (the mean of the L inner losses), ``loss_first`` (the meta
    parameters' loss on the new batch), ``loss_last``, ``loss_drop`` = 1 − loss_last / loss_first
    and ``explore_distance`` = ‖θᴸ − θ⁰‖ (L2 over all trainable parameters: how far the inner
    trajectory went), measured in a meta-step pre-hook before the meta step moves θ⁰.
    """

    kind = "reptile"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        settings = self.stage.settings
        self.augment = None
        if settings.augment:
            self.augment_rng = torch.Generator().manual_seed(seed_of(self.seed, "augment", self.rank))
            self.augment = TaskAugmentation(generator=self.augment_rng)
        self._explore_distance = math.nan
        self._iteration_buffers: list[Tensor] = []
        self.optimizer.register_meta_step_pre_hook(self._measure_exploration)
        if settings.discard_bn_stats:
            # A post hook runs before the optimizer saves the buffers for the next iteration.
            self.optimizer.register_meta_step_post_hook(self._discard_bn_stats)

    @property
    def synced(self) -> bool:
        return self.world_size > 1 and not self.local_mode  # local mode: ranks explore alone

    def _optimizer(self, params: list[Tensor], updates: int) -> torch.optim.Optimizer:
        settings = self.stage.settings
        inner = torch.optim.SGD(params, lr=settings.inner_lr)  # eq. 1: plain SGD inner steps
        local = {"process_group": torch.distributed.group.WORLD} if self.local_mode else {}
        return ReptileOptimizer(inner, settings.inner_steps, meta_lr=settings.meta_lr, on_nonfinite=self.on_nonfinite,
                                module=self.model, **local)

    @torch.no_grad()
    def _measure_exploration(self, optimizer: ReptileOptimizer) -> None:
        explored = [p for group in optimizer.inner.param_groups for p in group["params"]]
        squares = sum(float((p.detach().to(s.dtype) - s).pow(2).sum())
                      for p, s in zip(explored, optimizer.meta_parameters(), strict=True))
        self._explore_distance = math.sqrt(squares)

    @torch.no_grad()
    def _discard_bn_stats(self, optimizer: ReptileOptimizer) -> None:
        """The authors discard the inner trajectory's BN statistics: back to the iteration's start."""
        for b, saved in zip(self.model.buffers(), self._iteration_buffers, strict=True):
            b.copy_(saved)

    def updates(self, model: nn.Module, batches: Iterable[dict]) -> Iterator[dict]:
        settings = self.stage.settings
        losses: list[float] = []
        optimizer = self.optimizer
        assert isinstance(optimizer, ReptileOptimizer)
        for batch in FineGrainedTasks(batches, settings.inner_steps, settings.mode, self.augment):
            if settings.discard_bn_stats and not losses:
                self._iteration_buffers = [b.detach().clone() for b in self.model.buffers()]
            loss = self.optimizer_step(functools.partial(self._backward, model, batch))
            losses.append(loss.item())
            if optimizer.last_outcome is not StepOutcome.ACCUMULATING:  # the meta step, taken or skipped
                yield {"loss": sum(losses) / len(losses), "loss_first": losses[0], "loss_last": losses[-1],
                       "loss_drop": 1 - losses[-1] / losses[0] if losses[0] else None,
                       "explore_distance": self._explore_distance,
                       "skipped": optimizer.last_outcome is StepOutcome.SKIPPED}
                losses = []


class FirstOrderMAMLStage(StageRunner):
    """First-order MAML: each batch split into support and query halves; L support steps of
    plain SGD (α), then the query gradient at θ' through an SGD meta step of lr β·α·L (the size of
    Reptile's step for the same (α, β, L) to first order)."""

    kind = "fomaml"

    def _optimizer(self, params: list[Tensor], updates: int) -> torch.optim.Optimizer:
        settings = self.stage.settings
        meta_lr = settings.meta_lr * settings.inner_lr * settings.inner_steps
        return FirstOrderMAML(torch.optim.SGD(params, lr=settings.inner_lr), settings.inner_steps,
                              meta_optimizer=functools.partial(torch.optim.SGD, lr=meta_lr),
                              on_nonfinite=self.on_nonfinite, module=self.model)

    def updates(self, model: nn.Module, batches: Iterable[dict]) -> Iterator[dict]:
        for batch in batches:
            keys = list(batch)
            halves = split_support_query(*(batch[k] for k in keys), dim=0)
            support, query = (dict(zip(keys, half, strict=True)) for half in halves)
            losses = []
            for _ in range(self.stage.settings.inner_steps):
                losses.append(self.optimizer_step(functools.partial(self._backward, model, support)).item())
            # ∇L_query(θ'), the first-order meta-gradient; the (L + 1)-th step: θ ← θ⁰, then the
            # meta step (or its skip)
            query_loss = self.optimizer_step(functools.partial(self._backward, model, query))
            yield {"loss": sum(losses) / len(losses), "loss_first": losses[0], "loss_last": losses[-1],
                   "query_loss": query_loss.item(),
                   "skipped": self.optimizer.last_outcome is StepOutcome.SKIPPED}


STAGE_RUNNERS: dict[str, type[StageRunner]] = {cls.kind: cls for cls in (SupervisedStage, ReptileStage,
                                                                          FirstOrderMAMLStage)}
"""The stage runner classes by stage kind."""


def stage_runner(stage: Stage) -> type[StageRunner]:
    """The class that trains ``stage`` (by its kind)."""
    return STAGE_RUNNERS[stage.kind]
