"""Checks shared by the func layer's ``BatchedReptile`` and ``MAML``: the model, the loss, the
task batches, and vmap's randomness, with torch.optim-style messages."""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor, nn

__all__ = ["RANDOMNESS", "check_model_and_loss", "check_no_training_batchnorm", "check_tasks", "checked_loss"]

RANDOMNESS = ("error", "different", "same")


def check_no_training_batchnorm(model: nn.Module, who: str) -> None:
    """Refuse a model with a BatchNorm layer in training mode: vmapped per-task trajectories cannot share
    its running statistics.

    Raises:
        ValueError: naming the layer and `who` (the caller), with the ways out.
    """
    for name, module in model.named_modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and module.training:
            raise ValueError(
                f"{who}: BatchNorm layer {name or type(module).__name__!r} is in training mode; "
                "per-task trajectories cannot share its running statistics. Put BatchNorm in eval "
                "mode (model.apply(lambda m: m.eval() if isinstance(m, nn.BatchNorm2d) else None)), "
                "use GroupNorm/LayerNorm, or use ReptileOptimizer, which runs one shared trajectory."
            )


def check_model_and_loss(model: object, loss_fn: object, who: str) -> None:
    """An ``nn.Module`` with trainable parameters and a callable loss: checked at construction."""
    if not isinstance(model, nn.Module):
        raise TypeError(f"Invalid model: expected an nn.Module, got {type(model).__name__}")
    if not callable(loss_fn):
        raise TypeError(f"Invalid loss_fn: {loss_fn!r} is not callable")
    if not any(p.requires_grad for p in model.parameters()):
        raise ValueError(f"Invalid model: {who} needs trainable parameters, and "
                         f"{type(model).__name__} has none with requires_grad=True")


def check_tasks(pair: object, what: str, task_dim: bool = True) -> tuple[Tensor, Tensor]:
    """``(x, y)`` tensors shaped [K, n, ...] (or [n, ...] with ``task_dim=False``), K, n ≥ 1."""
    if not (isinstance(pair, (tuple, list)) and len(pair) == 2
            and all(isinstance(t, Tensor) for t in pair)):
        raise TypeError(f"Invalid {what}: expected a pair of tensors (x, y), got {pair!r:.80}")
    x, y = pair
    dims = ("tasks", "samples") if task_dim else ("samples",)
    for name, t in (("inputs", x), ("targets", y)):
        if t.dim() < len(dims):
            raise ValueError(f"Invalid {what}: {name} of shape {tuple(t.shape)} need dimensions "
                             f"[{', '.join(dims)}, ...]")
    for i, dim in enumerate(dims):
        if x.shape[i] != y.shape[i]:
            raise ValueError(f"Invalid {what}: inputs and targets disagree on the number of "
                             f"{dim}: {x.shape[i]} != {y.shape[i]}")
        if x.shape[i] == 0:
            raise ValueError(f"Invalid {what}: it holds no {dim} (need at least one)")
    return x, y


def checked_loss(loss_fn: Callable[[Tensor, Tensor], Tensor], prediction: Tensor, target: Tensor
                 ) -> Tensor:
    """``loss_fn(prediction, target)``, refusing floating-point targets that would broadcast.

    Regression targets must have the prediction's shape (an [n] target against an [n, 1]
    prediction would silently broadcast to [n, n] in ``mse_loss``); integer targets (class
    indices) are left to ``loss_fn``.
    """
    if target.is_floating_point() and prediction.shape != target.shape:
        raise ValueError(
            f"Invalid targets: per-task predictions of shape {tuple(prediction.shape)} and targets "
            f"of shape {tuple(target.shape)} would broadcast; give the targets the predictions' shape"
        )
    return loss_fn(prediction, target)
