"""A user's training script, typed, using reptile_opt's public API the way the docs show it.

tests/test_typing.py runs ``mypy --strict`` on this file (and runs it), so the library's
annotations are checked from the caller's side: what README.md, docs/quickstart.md and
docs/reptile_optimizer.md tell a user to write must type-check as written.
"""

from __future__ import annotations

import functools
import io
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import DataLoader, TensorDataset

from reptile_opt import (
    FineGrainedTasks,
    FirstOrderMAML,
    GradientAccumulation,
    LerpSGD,
    NonFiniteError,
    ReptileOptimizer,
)
from reptile_opt.func import MAML, BatchedReptile, sgd
from reptile_opt.functional import reptile_update

loss_fn = torch.nn.functional.mse_loss


def reptile_over_adamw() -> dict[str, Any]:
    """README's loop over AdamW: α and β schedules, FineGrainedTasks over a DataLoader."""
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    data = TensorDataset(torch.randn(32, 4), torch.randn(32, 1))
    opt = ReptileOptimizer(torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01),
                           inner_steps=4, meta_lr=0.5)
    alpha = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=32)  # per inner step
    beta = torch.optim.lr_scheduler.LinearLR(opt.meta_optimizer, 1.0, 0.2, total_iters=8)
    handle = opt.register_meta_step_post_hook(lambda opt: beta.step())  # per meta step
    tasks = FineGrainedTasks(DataLoader(data, batch_size=8, shuffle=True), opt)
    for epoch in range(2):
        tasks.set_epoch(epoch)
        for x, y in tasks:
            opt.zero_grad()
            loss_fn(model(x), y).backward()
            opt.step()
            alpha.step()
    handle.remove()
    steps: int = opt.inner_step_count
    meta_steps: int = opt.meta_step_count
    assert (steps, meta_steps) == (2 * len(tasks), 2 * tasks.meta_iterations)
    meta_weights: list[Tensor] = list(opt.meta_parameters())
    assert len(meta_weights) == len(list(model.parameters()))
    return {"model": model.state_dict(), "opt": opt.state_dict(),
            "alpha": alpha.state_dict(), "beta": beta.state_dict()}


def resume(state: dict[str, Any]) -> ReptileOptimizer:
    """The quickstart's checkpoint round trip: torch.save, torch.load(weights_only=True), load_state_dict."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    opt = ReptileOptimizer(torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01),
                           inner_steps=4, meta_lr=0.5)
    model.load_state_dict(saved["model"])
    opt.load_state_dict(saved["opt"])
    return opt


def fine_grained_variants() -> None:
    """FineGrainedTasks' other forms: an int L, "fresh" mode, augmentation, a one-shot source."""
    batches = [(torch.randn(4, 3), torch.randn(4, 1)) for _ in range(5)]

    def jitter(batch: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        x, y = batch
        return x + 0.01 * torch.randn_like(x), y

    fresh = FineGrainedTasks(batches, 2, mode="fresh", augment=jitter, drop_last=False)
    served: list[tuple[Tensor, Tensor]] = list(fresh)
    assert len(served) == len(fresh) == 5 and fresh.inner_steps == 2
    model = torch.nn.Linear(3, 1)
    opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=1e-2), inner_steps=3,
                           meta_optimizer=functools.partial(torch.optim.Adam, lr=1e-3))
    for x, y in FineGrainedTasks(iter(batches), 3, optimizer=opt):
        opt.zero_grad()
        loss_fn(model(x), y).backward()
        opt.step()
    assert opt.meta_step_count == 5


def non_finite_and_amp() -> None:
    """docs/reptile_optimizer.md: on_nonfinite="skip", NonFiniteError, GradScaler on the wrapper."""
    model = torch.nn.Linear(3, 1)
    opt = ReptileOptimizer(torch.optim.Adam(model.parameters(), lr=1e-2), inner_steps=2, meta_lr=0.5,
                           on_nonfinite="skip", module=model)
    scaler = torch.amp.GradScaler("cpu")
    for _ in range(4):
        x, y = torch.randn(8, 3), torch.randn(8, 1)
        opt.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss = loss_fn(model(x).float(), y)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
    skipped: int = opt.skipped_steps
    assert opt.meta_step_count + skipped <= 2
    strict = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=1e-2), inner_steps=1,
                              meta_optimizer=functools.partial(LerpSGD, lr=0.5))
    raised = False
    try:
        strict.zero_grad()
        loss_fn(model(torch.randn(2, 3)), torch.full((2, 1), float("nan"))).backward()
        strict.step()
    except NonFiniteError:  # on_nonfinite="raise" (the default); the optimizer is ready to go on
        raised = True
    assert raised


def gradient_accumulation() -> None:
    """docs/quickstart.md: four micro-batches, one inner step on their mean gradient."""
    model = torch.nn.Linear(3, 1)
    acc = GradientAccumulation(torch.optim.SGD(model.parameters(), lr=1e-2), accumulation_steps=4)
    for _ in range(8):
        x, y = torch.randn(4, 3), torch.randn(4, 1)
        acc.zero_grad()
        loss_fn(model(x), y).backward()
        acc.step()
    assert acc.window_count == 2


def first_order_maml() -> None:
    """docs/reptile_optimizer.md: FirstOrderMAML, L support steps then the query step, resumed."""
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    opt = FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=0.1), inner_steps=2, meta_lr=0.5)
    for _ in range(3):
        x, y = torch.randn(8, 3), torch.randn(8, 1)
        support, query = (x[:4], y[:4]), (x[4:], y[4:])
        for inputs, targets in [support, support, query]:
            opt.zero_grad()
            loss_fn(model(inputs), targets).backward()
            opt.step()
    assert (opt.inner_step_count, opt.meta_step_count) == (6, 3)
    state: dict[str, Any] = opt.state_dict()
    again = FirstOrderMAML(torch.optim.SGD(model.parameters(), lr=0.1), inner_steps=2, meta_lr=0.5)
    again.load_state_dict(state)
    assert again.meta_step_count == 3


def func_layer() -> None:
    """docs/func.md: BatchedReptile and MAML on [K, n, ...] tasks; the functional update."""
    model = torch.nn.Linear(2, 1)
    x, y = torch.randn(4, 5, 2), torch.randn(4, 5, 1)  # K = 4 tasks of n = 5 samples
    batched = BatchedReptile(model, loss_fn, inner_steps=2, inner_optimizer=sgd(lr=0.1), meta_lr=0.5)
    inner_loss: Tensor = batched.step((x, y))
    maml = MAML(model, loss_fn, inner_steps=1, inner_lr=0.01, first_order=True)
    meta_loss: Tensor = maml.step((x[:, :3], y[:, :3]), (x[:, 3:], y[:, 3:]))
    assert bool(torch.isfinite(inner_loss)) and bool(torch.isfinite(meta_loss))
    meta = [torch.zeros(3)]
    reptile_update(meta, [torch.ones(3)], 0.5)
    assert torch.equal(meta[0], torch.full((3,), 0.5))


def main() -> None:
    state = reptile_over_adamw()
    assert resume(state).meta_step_count == 8
    fine_grained_variants()
    non_finite_and_amp()
    gradient_accumulation()
    first_order_maml()
    func_layer()


if __name__ == "__main__":
    main()
