"""MAML and first-order MAML (Finn et al. 2017) on ``torch.func``, vectorised over tasks.

For each task, θ' = θ − α ∇L_support(θ) (``inner_steps`` times); the meta loss is the mean over
tasks of L_query(θ'). Its gradient reaches ``model.parameters()`` through the inner gradients
(second order); with ``first_order=True`` the inner gradients are detached, giving FOMAML's
∇L_query(θ').

``step`` works through the K tasks in chunks: each chunk's tasks are adapted together (vmapped)
and its share of the meta loss is backpropagated at once, so only one chunk's graph is alive at
a time; the gradients left on the parameters are those of the whole step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from .._checks import check_bool, check_choice, check_count, check_rate
from ._checks import RANDOMNESS, check_model_and_loss, check_no_training_batchnorm, check_tasks, checked_loss

__all__ = ["MAML", "AUTO_CHUNK_BYTES"]

AUTO_CHUNK_BYTES = 64 * 2**20
"""`chunk_size="auto"` vectorises as many tasks as keep their adapted weights (one copy per inner step
and one for the query pass) within this many bytes; activations are not counted."""


class MAML:
    """MAML over K tasks per step: ``meta_loss = maml.step((xs, ys), (xq, yq))``.

    ``step`` calls ``backward`` on the meta loss, so gradients are left on
    ``model.parameters()`` for your outer optimizer. Tensors are shaped [K, n, ...].

    Args:
        chunk_size: tasks ``step`` adapts together and backpropagates before the next chunk, so
            memory holds one chunk's graph, not K tasks'. The gradients equal the all-at-once
            step's (to float rounding). ``"auto"`` (the default) vectorises all K tasks when
            ``K × (inner_steps + 1) × parameter bytes`` fits in ``AUTO_CHUNK_BYTES`` (64 MiB;
            small, dispatch-bound models, where vmap pays), else as many as fit, at least one;
            one task runs without vmap (big models, where vmap saves no time). ``None``: all K
            at once; an int: that many (1: the memory of one task's graph).
        randomness: vmap's randomness (dropout) for vectorised chunks; tasks that run one at a
            time draw their own random numbers, as ``"different"`` does.
    """

    def __init__(
        self,
        model: nn.Module,
        loss_fn: Callable[[Tensor, Tensor], Tensor],
        inner_steps: int = 1,
        inner_lr: float = 0.01,
        first_order: bool = False,
        *,
        chunk_size: int | Literal["auto"] | None = "auto",
        randomness: str = "error",
    ) -> None:
        check_model_and_loss(model, loss_fn, "MAML")
        inner_steps = check_count("inner_steps", inner_steps)
        inner_lr = check_rate("inner_lr", inner_lr)
        check_bool("first_order", first_order)
        if not (chunk_size is None or chunk_size == "auto"):
            if isinstance(chunk_size, str):
                raise ValueError(f"Invalid chunk_size: {chunk_size!r} (expected an int, None or 'auto')")
            chunk_size = check_count("chunk_size", chunk_size)
        check_choice("randomness", randomness, RANDOMNESS)
        self.model = model
        self.loss_fn = loss_fn
        self.inner_steps = inner_steps
        self.inner_lr = inner_lr
        self.first_order = first_order
        self.chunk_size: int | Literal["auto"] | None = chunk_size
        self.randomness = randomness
        # functional_call's weight tying walks the whole module tree per call (~0.4 ms on a
        # 121-tensor MLP); it is only needed where a tensor is registered under two names.
        self._tie_weights = any(
            len(list(named(remove_duplicate=False))) != len(list(named()))
            for named in (model.named_parameters, model.named_buffers)
        )

    def _loss(self, params: dict[str, Tensor], x: Tensor, y: Tensor) -> Tensor:
        # Buffers stay the module's own (MAML refuses training BatchNorm): swapping them in for
        # themselves would cost a Python call per buffer per forward.
        prediction = functional_call(self.model, params, (x,), tie_weights=self._tie_weights)
        return checked_loss(self.loss_fn, prediction, y)

    def _adapt(self, params: dict[str, Tensor], xs: Tensor, ys: Tensor, steps: int) -> dict[str, Tensor]:
        for _ in range(steps):
            grads = grad(self._loss)(params, xs, ys)
            if self.first_order:
                grads = {k: g.detach() for k, g in grads.items()}
            # θ − αg as one add: p − α·g would record a mul and a sub, and their backward a neg too.
            params = {k: p.add(grads[k], alpha=-self.inner_lr) for k, p in params.items()}
        return params

    def _task_loss(self, params: dict[str, Tensor], xs: Tensor, ys: Tensor, xq: Tensor, yq: Tensor) -> Tensor:
        """One task's query loss after adaptation, for ``vmap``."""
        return self._loss(self._adapt(params, xs, ys, self.inner_steps), xq, yq)

    def _single_task_loss(self, params: dict[str, Tensor], xs: Tensor, ys: Tensor, xq: Tensor, yq: Tensor
                          ) -> Tensor:
        """``_task_loss`` for one task with ``torch.autograd.grad``: without vmap's batching there
        is nothing for ``torch.func.grad``'s wrappers to buy, and they cost a third more time on a
        dispatch-bound model."""
        names, fast = list(params), list(params.values())
        for _ in range(self.inner_steps):
            loss = self._loss(dict(zip(names, fast, strict=True)), xs, ys)
            grads = torch.autograd.grad(loss, fast, create_graph=not self.first_order, allow_unused=True,
                                        materialize_grads=True)
            # Per tensor: torch._foreach_add is faster here but its backward keeps every g alive.
            fast = [p.add(g, alpha=-self.inner_lr) for p, g in zip(fast, grads, strict=True)]
            del loss, grads  # the graph keeps what it needs; the rest is free before the next pass
        return self._loss(dict(zip(names, fast, strict=True)), xq, yq)

    def params(self) -> dict[str, Tensor]:
        return {n: p for n, p in self.model.named_parameters() if p.requires_grad}

    def tasks_per_chunk(self, num_tasks: int) -> int:
        """How many of ``num_tasks`` tasks ``step`` adapts and backpropagates at a time."""
        num_tasks = check_count("num_tasks", num_tasks)
        if self.chunk_size is None:
            return num_tasks
        if self.chunk_size == "auto":
            weights = sum(p.numel() * p.element_size() for p in self.params().values())
            return max(1, min(num_tasks, AUTO_CHUNK_BYTES // ((self.inner_steps + 1) * weights)))
        return min(self.chunk_size, num_tasks)

    def adapt(self, support: tuple[Tensor, Tensor], *, steps: int | None = None,
              params: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        """Adapted parameters for one task (support tensors [n, ...]), e.g. for evaluation::

            adapted = maml.adapt((xs, ys), steps=8)
            pred = torch.func.functional_call(model, adapted, (xq,))
        """
        support = check_tasks(support, "support", task_dim=False)
        steps = self.inner_steps if steps is None else check_count("steps", steps)
        params = self.params() if params is None else params
        return self._adapt(params, *support, steps)

    def meta_loss(self, params: dict[str, Tensor], support: tuple[Tensor, Tensor],
                  query: tuple[Tensor, Tensor]) -> Tensor:
        """Mean query loss after adaptation, differentiable with respect to ``params``.

        One graph over all K tasks (an int ``chunk_size`` is vmap's: it vectorises fewer tasks
        at a time, but every task's graph lives until the caller's backward); ``step`` is the
        memory-bounded way to the meta-gradient.
        """
        support, query = check_support_query(support, query)
        check_no_training_batchnorm(self.model, "MAML")
        per_task = vmap(self._task_loss, in_dims=(None, 0, 0, 0, 0),
                        chunk_size=self.chunk_size if isinstance(self.chunk_size, int) else None,
                        randomness=self.randomness)
        return per_task(params, *support, *query).mean()

    def step(self, support: tuple[Tensor, Tensor], query: tuple[Tensor, Tensor]) -> Tensor:
        """Mean meta loss over K tasks; its gradient is accumulated into ``model.parameters()``.

        Tasks go ``tasks_per_chunk(K)`` at a time: adapt, query loss, backward of its share of
        the mean, then the chunk's graph is freed before the next chunk.
        """
        support, query = check_support_query(support, query)
        check_no_training_batchnorm(self.model, "MAML")
        params = self.params()
        tasks = support[0].shape[0]
        chunk = self.tasks_per_chunk(tasks)
        per_task = vmap(self._task_loss, in_dims=(None, 0, 0, 0, 0), randomness=self.randomness)
        total: Tensor | None = None
        for start in range(0, tasks, chunk):
            s = slice(start, start + chunk)
            if chunk == 1:
                loss = self._single_task_loss(params, support[0][start], support[1][start], query[0][start],
                                              query[1][start])
            else:
                loss = per_task(params, support[0][s], support[1][s], query[0][s], query[1][s]).sum()
            (loss / tasks).backward()
            total = loss.detach() if total is None else total + loss.detach()
            del loss  # its spent graph's nodes would otherwise live through the next chunk
        assert total is not None  # check_support_query refuses K = 0: the loop ran
        return total / tasks


def check_support_query(support: object, query: object
                        ) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:
    """Support and query pairs shaped [K, n, ...] with the same K (their n may differ)."""
    support, query = check_tasks(support, "support"), check_tasks(query, "query")
    if support[0].shape[0] != query[0].shape[0]:
        raise ValueError(
            "Support and query disagree on the number of tasks: "
            f"{support[0].shape[0]} != {query[0].shape[0]}"
        )
    return support, query
