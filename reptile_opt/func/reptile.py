"""BatchedReptile: Reptile with one inner trajectory per task, vectorised over tasks.

Each of the K tasks runs its own L inner steps from θ_meta (``torch.func.functional_call`` on
the model's parameters); the meta optimizer then takes a step with the pseudo-gradient
θ_meta − mean_k θᴸ_k, which for the default ``LerpSGD(lr=β)`` is

    θ_meta ← θ_meta + β (mean_k θᴸ_k − θ_meta).

This is the original Reptile's batched version. It holds K × parameters of memory for the
trajectories (``chunk_size`` bounds that to chunk_size × parameters); ``ReptileOptimizer``
instead runs one trajectory on the mean loss over the K tasks, in the memory of ordinary training.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad_and_value, vmap
from torch.optim import Optimizer

from .._checks import (
    check_built_meta_optimizer,
    check_choice,
    check_count,
    check_meta_optimizer_factory,
    check_rate,
)
from .._state_codec import STATE_VERSION, check_header, check_saved_count, check_saved_optimizer
from ..errors import NonFiniteError
from ..functional import all_finite
from ..lerp_sgd import LerpSGD, apply_meta_step
from ._checks import RANDOMNESS, check_model_and_loss, check_no_training_batchnorm, check_tasks, checked_loss
from .optimizers import FunctionalOptimizer, sgd

__all__ = ["BatchedReptile", "check_no_training_batchnorm"]  # the check is defined in ._checks, shared with MAML

ENGINES = ("vmap", "serial")


def check_chunk_size(chunk_size: object) -> int | None:
    return None if chunk_size is None else check_count("chunk_size", chunk_size)


def check_compile(compile: object) -> dict[str, Any] | None:  # noqa: A002
    """``compile=``: a bool, or a dict of ``torch.compile`` keyword arguments; the options or None."""
    if isinstance(compile, bool):
        return {} if compile else None
    if isinstance(compile, dict) and all(isinstance(k, str) for k in compile):
        unknown = sorted(set(compile) - {"fullgraph", "dynamic", "backend", "mode", "options", "disable"})
        if unknown:
            raise ValueError(f"Invalid compile: unknown torch.compile options {unknown}")
        return dict(compile)
    raise TypeError(f"Invalid compile: {compile!r} (expected True, False or a dict of torch.compile options)")


class BatchedReptile:
    """Reptile over K tasks per step, each with its own inner trajectory.

    The meta weights are the model's parameters, updated in place by ``step``, which follows
    their ``requires_grad`` at every step, as ``ReptileOptimizer`` does: a parameter with
    ``requires_grad=False`` sits out (held fixed in the inner trajectories, untouched by the
    meta step), whether it was frozen before or after construction. Low-precision weights
    (bf16, fp16) are averaged over the tasks in fp32 and rounded once to their dtype, so an
    inner lr of 0 leaves them bit-identical and β = 1 lands on the rounded mean.

    Args:
        model: an ``nn.Module``; its parameters are θ_meta and are updated in place by ``step``.
        loss_fn: ``loss_fn(prediction, target) -> scalar``.
        inner_steps: L, inner steps per task.
        inner_optimizer: a functional optimizer (``reptile_opt.func.sgd`` / ``adam``), started
            afresh for every task.
        meta_lr: β for the default ``LerpSGD(lr=meta_lr)`` meta optimizer. The default 1.0 is the
            original Reptile's outer step size for its batched version (Nichol et al. 2018,
            annealed there): the meta weights move to the mean of the K tasks' θᴸ, which is not
            the inner optimizer's own trajectory (``ReptileOptimizer``, with its one trajectory,
            defaults to 0.5 for that reason).
        meta_optimizer: a factory ``params -> Optimizer`` over the model's parameters, as in
            ``ReptileOptimizer``.
        engine: ``"vmap"`` (vectorised over tasks) or ``"serial"`` (a Python loop; the
            reference the vmap engine is tested against).
        chunk_size: tasks explored at a time by ``step``: memory for chunk_size trajectories
            instead of K.
        randomness: vmap's randomness for dropout and the like: ``"error"``, ``"different"``
            (independent per task) or ``"same"``.
        compile: ``torch.compile`` the per-task exploration (the vmapped trajectories, or with
            the serial engine one task's trajectory); ``True`` for torch.compile's defaults, or
            a dict of its keyword arguments (``{"dynamic": True}``, ``{"mode": ...}``,
            ``{"backend": ...}``). It compiles at the first ``step``; a new K, chunk or shot
            count recompiles once, after which that dimension is dynamic (``dynamic=True``
            makes all of them dynamic from the start): see docs/func.md.
    """

    def __init__(
        self,
        model: nn.Module,
        loss_fn: Callable[[Tensor, Tensor], Tensor],
        inner_steps: int,
        inner_optimizer: FunctionalOptimizer | None = None,
        meta_lr: float = 1.0,
        *,
        meta_optimizer: Callable[[list[dict[str, Any]]], Optimizer] | None = None,
        engine: str = "vmap",
        chunk_size: int | None = None,
        randomness: str = "error",
        compile: bool | dict[str, Any] = False,  # noqa: A002 - the contract's name, torch.compile's
    ) -> None:
        check_model_and_loss(model, loss_fn, "BatchedReptile")
        inner_steps = check_count("inner_steps", inner_steps)
        meta_lr = check_rate("meta_lr", meta_lr)
        if inner_optimizer is not None and not isinstance(inner_optimizer, FunctionalOptimizer):
            raise TypeError("Invalid inner_optimizer: use reptile_opt.func.sgd(...) or adam(...)")
        check_choice("engine", engine, ENGINES)
        chunk_size = check_chunk_size(chunk_size)
        check_choice("randomness", randomness, RANDOMNESS)
        compile_options = check_compile(compile)
        check_meta_optimizer_factory(meta_optimizer)

        self.model = model
        self.loss_fn = loss_fn
        self.inner_steps = inner_steps
        self.inner_optimizer = inner_optimizer or sgd(lr=0.02)
        self.engine = engine
        self.chunk_size = chunk_size
        self.randomness = randomness
        named = list(model.named_parameters())
        self._names = [n for n, _ in named]
        self._params: list[Tensor] = [p for _, p in named]  # θ_meta, in the meta optimizer's order
        groups: list[dict[str, Any]] = [{"params": self._params}]
        self.meta_optimizer = (LerpSGD(groups, lr=meta_lr) if meta_optimizer is None
                               else check_built_meta_optimizer(meta_optimizer(groups), groups))
        self.meta_step_count = 0
        self.compile = compile
        trajectories = self._trajectory
        if engine == "vmap":
            trajectories = vmap(self._trajectory, in_dims=(None, None, 0, 0), randomness=randomness)
        self._explore_fn = trajectories if compile_options is None else torch.compile(trajectories,
                                                                                      **compile_options)

    def _trajectory(self, params: dict[str, Tensor], buffers: dict[str, Tensor], x: Tensor, y: Tensor
                    ) -> tuple[dict[str, Tensor], Tensor]:
        """One task's L inner steps from ``params``; returns θᴸ and the last inner loss."""

        def task_loss(p: dict[str, Tensor]) -> Tensor:
            return checked_loss(self.loss_fn, functional_call(self.model, (p, buffers), (x,)), y)

        state = self.inner_optimizer.init(params)
        for _ in range(self.inner_steps):
            grads, loss = grad_and_value(task_loss)(params)
            params, state = self.inner_optimizer.update(grads, state, params)
        return params, loss

    def explore(self, batch: tuple[Tensor, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
        """Every task's θᴸ, stacked on a leading K dimension, and every task's last inner loss."""
        x, y = check_tasks(batch, "batch")
        check_no_training_batchnorm(self.model, "BatchedReptile")
        # the trained parameters; frozen ones come from the model
        params = {n: p.detach() for n, p in self._trained()}
        buffers = dict(self.model.named_buffers())
        if self.engine == "vmap":
            return self._explore_fn(params, buffers, x, y)
        results = [self._explore_fn(params, buffers, x[k], y[k]) for k in range(x.shape[0])]
        stacked = {n: torch.stack([r[0][n] for r in results]) for n in params}
        return stacked, torch.stack([r[1] for r in results])

    def step(self, batch: tuple[Tensor, Tensor]) -> Tensor:
        """One meta-iteration over ``batch = (x, y)`` shaped [K, n, ...]; returns the mean last inner loss.

        Tasks are explored ``chunk_size`` at a time and their θᴸ summed as they come, so at most
        ``chunk_size`` trajectories are held at once. A non-finite inner loss or explored weight
        raises ``NonFiniteError`` before the meta step, with the model untouched.
        """
        x, y = check_tasks(batch, "batch")
        tasks = x.shape[0]
        chunk = self.chunk_size or tasks
        trained = self._trained()
        # the sum over tasks in fp32 at least: a bf16 sum of K trajectories would drift
        sums = [(n, torch.promote_types(p.dtype, torch.float32)) for n, p in trained]
        total: list[Tensor] = []
        losses = []
        for start in range(0, tasks, chunk):
            explored, loss = self.explore((x[start : start + chunk], y[start : start + chunk]))
            partial = [explored[n].sum(dim=0, dtype=dtype) for n, dtype in sums]
            total = partial if not total else [t + p for t, p in zip(total, partial, strict=True)]
            losses.append(loss)
        mean_loss = torch.cat(losses).mean().detach()
        if not all_finite([mean_loss, *total]):
            raise NonFiniteError(
                f"BatchedReptile: a non-finite inner loss or trajectory reached meta step "
                f"{self.meta_step_count + 1}; the model is untouched"
            )
        params = [p for _, p in trained]
        with torch.no_grad():  # the mean, rounded once to the weights' dtype
            mean = [(t / tasks).to(p.dtype) for t, p in zip(total, params, strict=True)]
            apply_meta_step(self.meta_optimizer, [params], [mean])
        self.meta_step_count += 1
        return mean_loss

    def _trained(self) -> list[tuple[str, Tensor]]:
        """The parameters with ``requires_grad=True`` now, by name; frozen ones sit the step out."""
        trained = [(n, p) for n, p in zip(self._names, self._params, strict=True) if p.requires_grad]
        if not trained:
            raise ValueError(f"Invalid model: BatchedReptile needs trainable parameters, and "
                             f"{type(self.model).__name__} has none with requires_grad=True")
        return trained

    def state_dict(self) -> dict[str, Any]:
        """The meta optimizer's state and the counter, in the wrappers' versioned format."""
        return {"kind": "BatchedReptile", "version": STATE_VERSION,
                "meta_optimizer": self.meta_optimizer.state_dict(),
                "meta_optimizer_type": type(self.meta_optimizer).__qualname__,
                "param_shapes": [list(p.shape) for p in self._params],
                "inner_steps": self.inner_steps, "meta_step_count": self.meta_step_count}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a ``state_dict()``: all of it is checked (kind, version, layout, inner_steps) first."""
        owner = "BatchedReptile"
        check_header(state_dict, owner, ("meta_optimizer", "meta_optimizer_type", "param_shapes", "inner_steps",
                                         "meta_step_count"))
        shapes = [list(p.shape) for p in self._params]
        if state_dict["param_shapes"] != shapes:
            raise ValueError(f"Invalid {owner} state_dict: param_shapes {state_dict['param_shapes']} do not match "
                             f"the model's {shapes}")
        if check_saved_count(state_dict, "inner_steps", owner, minimum=1) != self.inner_steps:
            raise ValueError(f"Invalid {owner} state_dict: inner_steps {state_dict['inner_steps']}, but this "
                             f"one's is {self.inner_steps}")
        if state_dict["meta_optimizer_type"] != type(self.meta_optimizer).__qualname__:
            raise ValueError(f"Invalid {owner} state_dict: meta_optimizer_type {state_dict['meta_optimizer_type']} "
                             f"state, but the meta optimizer here is {type(self.meta_optimizer).__qualname__}")
        check_saved_optimizer(state_dict["meta_optimizer"], self.meta_optimizer, "meta_optimizer", owner)
        count = check_saved_count(state_dict, "meta_step_count", owner)
        self.meta_optimizer.load_state_dict(state_dict["meta_optimizer"])
        self.meta_step_count = count
