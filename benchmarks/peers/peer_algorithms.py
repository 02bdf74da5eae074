"""The implementations compared in benchmarks/peers/, and hand-written references of the published algorithms.

Every runner owns one model and one stream of batches and exposes ``meta_iteration()``: the work
of one meta-iteration (L inner steps and, where the algorithm has one, its meta step or sync).

* "fresh" mode (a new batch per inner step; Lookahead with k = L, α = β): plain SGD,
  ``ReptileOptimizer`` fed by ``FineGrainedTasks(mode="fresh")``, and the Lookahead wrappers of
  timm, torch-optimizer and pytorch_optimizer.
* "same" mode (one batch served L times, the paper's eq. 1): plain SGD, ``ReptileOptimizer`` fed
  by ``FineGrainedTasks(mode="same")``, the paper's deep-copy pseudo-code and a learn2learn-style
  per-task deep-copy loop (``examples/vision/reptile_miniimagenet.py`` written out by hand:
  learn2learn itself does not build on Python 3.11).
* second-order MAML: ``reptile_opt.func.MAML`` (its default, and both of its modes: one task
  at a time, every task vmapped at once), higher and TorchOpt (task by task), and a reference
  with ``torch.autograd.grad(create_graph=True)``.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable, Iterator

import torch
from torch import nn
from torch.func import functional_call

from reptile_opt import FineGrainedTasks, ReptileOptimizer

LossFn = Callable[[nn.Module, object], torch.Tensor]  # (model, batch) -> loss


class Stepper:
    """L inner steps per meta-iteration with ``opt``, one batch pulled per step ("fresh")."""

    pulls_per_step = True

    def __init__(self, model: nn.Module, loss_fn: LossFn, opt: torch.optim.Optimizer,
                 stream: Iterator, inner_steps: int) -> None:
        self.model, self.loss_fn, self.opt, self.stream, self.inner_steps = model, loss_fn, opt, stream, inner_steps

    def meta_iteration(self) -> None:
        batch = None if self.pulls_per_step else next(self.stream)
        for _ in range(self.inner_steps):
            if self.pulls_per_step:
                batch = next(self.stream)
            self.opt.zero_grad()
            self.loss_fn(self.model, batch).backward()
            self.opt.step()


class SameStepper(Stepper):
    """Plain inner SGD on one batch served L times (the "same" baseline)."""

    pulls_per_step = False


# ---------------------------------------------------------------------------------------------
# Fresh mode: plain SGD, ReptileOptimizer and the Lookahead wrappers. ``pool`` is a list of
# batches, cycled; ``inner`` builds the inner optimizer from a model.

def plain_fresh(model, loss_fn, pool, inner, inner_steps, beta):
    return Stepper(model, loss_fn, inner(model), itertools.cycle(pool), inner_steps)


def reptile_fresh(model, loss_fn, pool, inner, inner_steps, beta):
    opt = ReptileOptimizer(inner(model), inner_steps, meta_lr=beta)
    tasks = FineGrainedTasks(itertools.cycle(pool), inner_steps, mode="fresh", drop_last=False)
    return Stepper(model, loss_fn, opt, iter(tasks), inner_steps)


def timm_lookahead(model, loss_fn, pool, inner, inner_steps, beta):
    from timm.optim import Lookahead

    return Stepper(model, loss_fn, Lookahead(inner(model), alpha=beta, k=inner_steps),
                   itertools.cycle(pool), inner_steps)


def torch_optimizer_lookahead(model, loss_fn, pool, inner, inner_steps, beta):
    from torch_optimizer import Lookahead

    return Stepper(model, loss_fn, Lookahead(inner(model), k=inner_steps, alpha=beta),
                   itertools.cycle(pool), inner_steps)


def pytorch_optimizer_lookahead(model, loss_fn, pool, inner, inner_steps, beta):
    from pytorch_optimizer import Lookahead

    return Stepper(model, loss_fn, Lookahead(inner(model), k=inner_steps, alpha=beta),
                   itertools.cycle(pool), inner_steps)


FRESH = {
    "plain SGD (no meta step)": (plain_fresh, None),
    "ReptileOptimizer, fresh": (reptile_fresh, None),
    "timm Lookahead": (timm_lookahead, "timm"),
    "torch-optimizer Lookahead": (torch_optimizer_lookahead, "torch-optimizer"),
    "pytorch_optimizer Lookahead": (pytorch_optimizer_lookahead, "pytorch_optimizer"),
}


def lookahead_reference(model: nn.Module, loss_fn: LossFn, batches: list, inner, k: int, alpha: float,
                        variant: str = "paper") -> list[list[torch.Tensor]]:
    """Lookahead written out (Zhang et al. 2019, Algorithm 1); the weights after every step.

    ``variant``: ``"paper"`` — slow weights φ₀ = θ₀, a sync after steps k, 2k, ...;
    ``"lazy"`` — no slow weights until the first sync (after k steps), where they are created
    from the fast weights, so that sync is a no-op and Lookahead starts from θ_k;
    ``"after first step"`` — the slow weights are created from the fast weights after step 1,
    and syncs follow after steps 1 + k, 1 + 2k, ...
    """
    params = list(model.parameters())
    opt = inner(model)
    slow = [p.detach().clone() for p in params] if variant == "paper" else None
    trajectory = []
    for t, batch in enumerate(batches, start=1):
        opt.zero_grad()
        loss_fn(model, batch).backward()
        opt.step()
        due = (t - 1) % k == 0 if variant == "after first step" else t % k == 0
        if due:
            with torch.no_grad():
                if slow is None:
                    slow = [p.detach().clone() for p in params]
                for p, s in zip(params, slow, strict=True):
                    s.add_(p - s, alpha=alpha)
                    p.copy_(s)
        trajectory.append([p.detach().clone() for p in params])
    return trajectory


# ---------------------------------------------------------------------------------------------
# Same mode: one batch per meta-iteration, L inner steps on it.

def plain_same(model, loss_fn, pool, inner, inner_steps, beta):
    return SameStepper(model, loss_fn, inner(model), itertools.cycle(pool), inner_steps)


def reptile_same(model, loss_fn, pool, inner, inner_steps, beta):
    opt = ReptileOptimizer(inner(model), inner_steps, meta_lr=beta)
    # FineGrainedTasks serves each batch L times: one pulled per inner step, as in a user's loop.
    return Stepper(model, loss_fn, opt, iter(FineGrainedTasks(itertools.cycle(pool), inner_steps)), inner_steps)


class PaperPseudoCode:
    """The supplement's listing: deep-copy the meta model and build a new inner optimizer each meta-iteration.

    The meta optimizer, ``SGD(lr=β)``, steps on ``meta_param.grad = meta_param − inner_param``.
    BatchNorm buffers are updated in the copy and dropped with it (the meta model's stay put).
    """

    def __init__(self, model, loss_fn, pool, inner, inner_steps, beta):
        self.model, self.loss_fn, self.inner, self.inner_steps = model, loss_fn, inner, inner_steps
        self.stream = itertools.cycle(pool)
        self.meta_optimizer = torch.optim.SGD(model.parameters(), lr=beta)

    def meta_iteration(self) -> None:
        batch = next(self.stream)
        self.meta_optimizer.zero_grad()
        inner_model = copy.deepcopy(self.model)
        inner_optimizer = self.inner(inner_model)
        for _ in range(self.inner_steps):
            inner_optimizer.zero_grad()
            self.loss_fn(inner_model, batch).backward()
            inner_optimizer.step()
        with torch.no_grad():
            for meta_param, inner_param in zip(self.model.parameters(), inner_model.parameters(), strict=True):
                meta_param.grad = meta_param - inner_param
        self.meta_optimizer.step()


class Learn2LearnStyle:
    """learn2learn's ``reptile_miniimagenet.py`` loop, by hand, on ``meta_bsz`` tasks per meta-iteration.

    Per task: ``learner = deepcopy(model)`` (its ``.grad`` zeros included, as in the script), a
    new inner optimizer loaded with the previous task's ``state_dict`` (the script hands Adam's
    state on), ``train_steps`` adaptation steps on the task's batch; ``p.grad -= learner``
    accumulates; then ``p.grad = p + mean(−learner)`` and ``SGD(meta_lr).step()``. With
    ``meta_bsz = 1`` and one batch per task this is eq. 1, ``ReptileOptimizer``'s "same" mode.
    """

    def __init__(self, model, loss_fn, pool, inner, inner_steps, beta, meta_bsz: int = 1):
        self.model, self.loss_fn, self.inner, self.inner_steps = model, loss_fn, inner, inner_steps
        self.stream, self.meta_bsz = itertools.cycle(pool), meta_bsz
        self.opt = torch.optim.SGD(model.parameters(), beta)
        self.adapt_opt_state = inner(model).state_dict()

    def meta_iteration(self) -> None:
        self.opt.zero_grad()
        for p in self.model.parameters():
            p.grad = torch.zeros_like(p.data)
        for _ in range(self.meta_bsz):
            batch = next(self.stream)
            learner = copy.deepcopy(self.model)
            adapt_opt = self.inner(learner)
            adapt_opt.load_state_dict(self.adapt_opt_state)
            for _ in range(self.inner_steps):
                adapt_opt.zero_grad()
                self.loss_fn(learner, batch).backward()
                adapt_opt.step()
            self.adapt_opt_state = adapt_opt.state_dict()
            for p, ell in zip(self.model.parameters(), learner.parameters(), strict=True):
                p.grad.data.add_(-ell.data)
        for p in self.model.parameters():
            p.grad.data.mul_(1.0 / self.meta_bsz).add_(p.data)
        self.opt.step()


SAME = {
    "plain SGD (no meta step)": (plain_same, None),
    "ReptileOptimizer, same": (reptile_same, None),
    "paper pseudo-code (deepcopy + new SGD)": (PaperPseudoCode, None),
    "learn2learn-style loop (deepcopy per task)": (Learn2LearnStyle, None),
}


def reptile_reference(model: nn.Module, loss_fn: LossFn, batches: list, lr: float, inner_steps: int,
                      beta: float) -> list[list[torch.Tensor]]:
    """Eq. 1 written out on tensors: L plain-SGD steps on each batch from θ, then θ ← θ + β(θᴸ − θ)."""
    names = [n for n, _ in model.named_parameters()]
    theta = [p.detach().clone() for p in model.parameters()]
    trajectory = []
    for batch in batches:
        fast = [t.clone().requires_grad_() for t in theta]
        for _ in range(inner_steps):
            loss = loss_fn(lambda *a, f=fast: functional_call(model, dict(zip(names, f, strict=True)), a), batch)
            grads = torch.autograd.grad(loss, fast)
            fast = [(f - lr * g).detach().requires_grad_() for f, g in zip(fast, grads, strict=True)]
        theta = [t + beta * (f.detach() - t) for t, f in zip(theta, fast, strict=True)]
        trajectory.append([t.clone() for t in theta])
    return trajectory


# ---------------------------------------------------------------------------------------------
# Second-order MAML: one step = the mean query loss over K tasks after L inner SGD steps on each
# task's support set, and its backward to model.parameters(). Tasks are shaped [K, n, ...].

def maml_ours(model, loss, support, query, inner_steps, lr, chunk_size="auto"):
    from reptile_opt.func import MAML

    MAML(model, loss, inner_steps=inner_steps, inner_lr=lr, chunk_size=chunk_size).step(support, query)


def maml_ours_one_task_at_a_time(model, loss, support, query, inner_steps, lr):
    """The memory-bounded mode: each task adapted, backpropagated and freed before the next."""
    maml_ours(model, loss, support, query, inner_steps, lr, chunk_size=1)


def maml_ours_all_at_once(model, loss, support, query, inner_steps, lr):
    """Every task vmapped in one graph and one backward."""
    maml_ours(model, loss, support, query, inner_steps, lr, chunk_size=None)


def maml_higher(model, loss, support, query, inner_steps, lr):
    import higher

    inner = torch.optim.SGD(model.parameters(), lr=lr)
    k = support[0].shape[0]
    for t in range(k):
        with higher.innerloop_ctx(model, inner, copy_initial_weights=False) as (fmodel, diffopt):
            for _ in range(inner_steps):
                diffopt.step(loss(fmodel(support[0][t]), support[1][t]))
            (loss(fmodel(query[0][t]), query[1][t]) / k).backward()


def maml_torchopt(model, loss, support, query, inner_steps, lr):
    import torchopt

    inner = torchopt.MetaSGD(model, lr=lr)
    state = torchopt.extract_state_dict(model)
    k = support[0].shape[0]
    for t in range(k):
        for _ in range(inner_steps):
            inner.step(loss(model(support[0][t]), support[1][t]))
        (loss(model(query[0][t]), query[1][t]) / k).backward()
        torchopt.recover_state_dict(model, state)


MAML_IMPLEMENTATIONS = {
    "reptile_opt func.MAML (default, chunk_size='auto')": (maml_ours, None),
    "reptile_opt func.MAML (chunk_size=1)": (maml_ours_one_task_at_a_time, None),
    "reptile_opt func.MAML (chunk_size=None)": (maml_ours_all_at_once, None),
    "higher (innerloop_ctx)": (maml_higher, "higher"),
    "TorchOpt (MetaSGD)": (maml_torchopt, "torchopt"),
}


def maml_reference(model: nn.Module, loss, support, query, inner_steps: int, lr: float) -> list[torch.Tensor]:
    """MAML's meta-gradient (Finn et al. 2017) with ``autograd.grad(create_graph=True)``, task by task."""
    names = [n for n, _ in model.named_parameters()]
    params = list(model.parameters())
    k = support[0].shape[0]
    total = 0.0
    for t in range(k):
        fast = params
        for _ in range(inner_steps):
            weights = dict(zip(names, fast, strict=True))
            inner_loss = loss(functional_call(model, weights, (support[0][t],)), support[1][t])
            grads = torch.autograd.grad(inner_loss, fast, create_graph=True)
            fast = [f - lr * g for f, g in zip(fast, grads, strict=True)]
        weights = dict(zip(names, fast, strict=True))
        total = total + loss(functional_call(model, weights, (query[0][t],)), query[1][t]) / k
    return [g.detach() for g in torch.autograd.grad(total, params)]


def sgd(lr: float, **kwargs) -> Callable[[nn.Module], torch.optim.Optimizer]:
    """An inner-optimizer factory ``model -> torch.optim.SGD(model.parameters(), lr, ...)``."""
    return lambda model: torch.optim.SGD(model.parameters(), lr=lr, **kwargs)


def adam(lr: float, **kwargs) -> Callable[[nn.Module], torch.optim.Optimizer]:
    return lambda model: torch.optim.Adam(model.parameters(), lr=lr, **kwargs)

