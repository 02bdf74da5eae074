"""Few-shot sine-wave regression, the setting of the MAML and Reptile papers.

A task is y = A·sin(x − φ) with amplitude A ~ U[0.1, 5], phase φ ~ U[0, π], x ~ U[−5, 5].
"""

from __future__ import annotations

import math

import torch
from torch import nn


def sample_tasks(count: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    amplitude = torch.empty(count, 1, 1).uniform_(0.1, 5.0, generator=generator)
    phase = torch.empty(count, 1, 1).uniform_(0.0, math.pi, generator=generator)
    return amplitude, phase


def sample_points(amplitude, phase, shots: int, generator: torch.Generator):
    """[K, shots, 1] inputs and targets for K tasks."""
    x = torch.empty(amplitude.shape[0], shots, 1).uniform_(-5.0, 5.0, generator=generator)
    return x, amplitude * torch.sin(x - phase)


def mlp(seed: int = 0) -> nn.Module:
    """The papers' 1-40-40-1 ReLU network."""
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(1, 40), nn.ReLU(), nn.Linear(40, 40), nn.ReLU(), nn.Linear(40, 1))


def adaptation_curve(model: nn.Module, tasks, *, shots: int, lr: float, steps: list[int],
                     generator: torch.Generator) -> dict[int, float]:
    """Mean query MSE after fine-tuning a copy of ``model`` with SGD on ``shots`` points per task."""
    amplitude, phase = tasks
    errors = {s: 0.0 for s in steps}
    for k in range(amplitude.shape[0]):
        xs, ys = sample_points(amplitude[k : k + 1], phase[k : k + 1], shots, generator)
        xq, yq = sample_points(amplitude[k : k + 1], phase[k : k + 1], 100, generator)
        learner = mlp()
        learner.load_state_dict(model.state_dict())
        opt = torch.optim.SGD(learner.parameters(), lr=lr)
        for step in range(max(steps) + 1):
            if step in errors:
                with torch.no_grad():
                    errors[step] += nn.functional.mse_loss(learner(xq[0]), yq[0]).item()
            opt.zero_grad()
            nn.functional.mse_loss(learner(xs[0]), ys[0]).backward()
            opt.step()
    return {s: e / amplitude.shape[0] for s, e in errors.items()}
