"""Pure functional inner optimizers over dicts of tensors, usable under ``vmap`` and ``grad``.

An optimizer is an ``(init, update)`` pair, optax style::

    state = opt.init(params)
    params, state = opt.update(grads, state, params)

Nothing is updated in place, so the same code runs per task under ``torch.func.vmap`` and
stays differentiable under ``torch.func.grad`` (MAML). The trajectories match
``torch.optim.SGD`` (without dampening) and ``torch.optim.Adam`` / ``AdamW``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import Tensor

__all__ = ["FunctionalOptimizer", "sgd", "adam"]

Params = dict[str, Tensor]


class FunctionalOptimizer(NamedTuple):
    """A pure inner optimizer: ``state = init(params)``, ``params, state = update(grads, state, params)``.

    ``params`` and ``grads`` are dicts of tensors keyed by parameter name (what
    ``torch.func.functional_call`` takes); nothing is changed in place, so one optimizer runs
    per task under ``vmap`` and is differentiated through under ``grad``. Build one with
    `sgd` or `adam`, or write your own pair of functions.
    """

    init: Callable[[Params], Any]
    update: Callable[[Params, Any, Params], tuple[Params, Any]]


def sgd(lr: float, momentum: float = 0.0, weight_decay: float = 0.0, nesterov: bool = False
        ) -> FunctionalOptimizer:
    """``torch.optim.SGD(lr, momentum, weight_decay=..., nesterov=...)``, dampening 0."""
    if not lr >= 0.0:
        raise ValueError(f"Invalid learning rate: {lr}")
    if not momentum >= 0.0:
        raise ValueError(f"Invalid momentum value: {momentum}")
    if not weight_decay >= 0.0:
        raise ValueError(f"Invalid weight_decay value: {weight_decay}")
    if nesterov and momentum <= 0:
        raise ValueError("Nesterov momentum requires a momentum")

    def init(params: Params) -> Params:
        # torch.optim starts the buffer at the first gradient; momentum·0 + g is the same.
        return {k: torch.zeros_like(p) for k, p in params.items()} if momentum else {}

    def update(grads: Params, state: Params, params: Params) -> tuple[Params, Params]:
        new_params, new_state = {}, {}
        for k, p in params.items():
            g = grads[k]
            if weight_decay:
                g = g + weight_decay * p
            if momentum:
                buf = momentum * state[k] + g
                new_state[k] = buf
                g = g + momentum * buf if nesterov else buf
            new_params[k] = p - lr * g
        return new_params, new_state

    return FunctionalOptimizer(init, update)


def adam(lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
         weight_decay: float = 0.0, *, decoupled_weight_decay: bool = False) -> FunctionalOptimizer:
    """``torch.optim.Adam`` (or ``AdamW`` with ``decoupled_weight_decay=True``)."""
    if not lr >= 0.0:
        raise ValueError(f"Invalid learning rate: {lr}")
    if not eps >= 0.0:
        raise ValueError(f"Invalid epsilon value: {eps}")
    for i, beta in enumerate(betas):
        if not 0.0 <= beta < 1.0:
            raise ValueError(f"Invalid beta parameter at index {i}: {beta}")
    if not weight_decay >= 0.0:
        raise ValueError(f"Invalid weight_decay value: {weight_decay}")
    beta1, beta2 = betas

    def init(params: Params) -> dict[str, Any]:
        return {
            "step": 0,
            "exp_avg": {k: torch.zeros_like(p) for k, p in params.items()},
            "exp_avg_sq": {k: torch.zeros_like(p) for k, p in params.items()},
        }

    def update(grads: Params, state: dict[str, Any], params: Params) -> tuple[Params, dict[str, Any]]:
        step = state["step"] + 1
        bias_correction1 = 1 - beta1**step
        bias_correction2_sqrt = (1 - beta2**step) ** 0.5
        new_params, exp_avgs, exp_avg_sqs = {}, {}, {}
        for k, p in params.items():
            g = grads[k]
            if weight_decay and decoupled_weight_decay:
                p = p * (1 - lr * weight_decay)
            elif weight_decay:
                g = g + weight_decay * p
            m = torch.lerp(state["exp_avg"][k], g, 1 - beta1)
            v = state["exp_avg_sq"][k] * beta2 + (1 - beta2) * g * g
            denom = v.sqrt() / bias_correction2_sqrt + eps
            new_params[k] = p - (lr / bias_correction1) * m / denom
            exp_avgs[k], exp_avg_sqs[k] = m, v
        return new_params, {"step": step, "exp_avg": exp_avgs, "exp_avg_sq": exp_avg_sqs}

    return FunctionalOptimizer(init, update)
