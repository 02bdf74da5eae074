"""The two workloads: the micro one (bench_meta_step.py's 121-tensor MLP) and the realistic one (DepthNet)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class Workload:
    """Reptile / Lookahead work: ``pool`` is cycled, one batch per inner step ("fresh") or per
    meta-iteration ("same"); every variant gets the same model (same seed) and the same batches."""

    name: str
    make_model: Callable[[], nn.Module]
    pool: list
    loss_fn: Callable[[nn.Module, object], torch.Tensor]
    lr: float  # inner SGD
    inner_steps: int  # L = k
    beta: float  # β = α
    iterations: int  # meta-iterations per timing
    rounds: int


@dataclass
class MamlWorkload:
    name: str
    make_model: Callable[[], nn.Module]
    loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (prediction, target)
    support: tuple[torch.Tensor, torch.Tensor]  # [K, n, ...]
    query: tuple[torch.Tensor, torch.Tensor]
    inner_steps: int
    lr: float
    rounds: int


def mlp121() -> nn.Module:
    """bench_meta_step.py's model: 60 × Linear(64, 64) and a bias-free Linear(64, 1), 121 tensors."""
    torch.manual_seed(0)
    return nn.Sequential(*[nn.Linear(64, 64) for _ in range(60)], nn.Linear(64, 1, bias=False))


def _mse(model: nn.Module, batch) -> torch.Tensor:
    x, y = batch
    return nn.functional.mse_loss(model(x), y)


def micro(rounds: int = 30) -> Workload:
    g = torch.Generator().manual_seed(0)
    pool = [(torch.randn(4, 64, generator=g), torch.randn(4, 1, generator=g)) for _ in range(16)]
    return Workload("micro: 121-tensor MLP, batch 4", mlp121, pool, _mse, lr=1e-3, inner_steps=4, beta=0.5,
                    iterations=5, rounds=rounds)


def _depth_batches(n: int, size: int = 128, batch: int = 8) -> list[dict]:
    from depth_recipes.data import create_dataset
    from depth_recipes.training import collate

    data = create_dataset("synthetic/replica", "train", size=(size, size), seed=0)
    return [collate([data[i] for i in range(j * batch, (j + 1) * batch)]) for j in range(n)]


def depthnet(train: bool = True) -> nn.Module:
    from depth_recipes.models import DepthNet

    torch.manual_seed(0)
    return DepthNet("resnet18", max_depth=10.0).train(train)


def _depth_loss(model: nn.Module, batch: dict) -> torch.Tensor:
    from depth_recipes.losses import DepthLoss

    return DepthLoss()(model(batch["image"]), batch["depth"], batch["valid"])


def depth(rounds: int = 4) -> Workload:
    """ResNet-18 DepthNet (14.3 M parameters, 82 tensors), 128 × 128, batch 8, DepthLoss (L2),
    BatchNorm in training mode; 4 rendered ``synthetic/replica`` batches, cycled."""
    return Workload("realistic: DepthNet resnet18, 128², batch 8", depthnet, _depth_batches(4), _depth_loss,
                    lr=1e-3, inner_steps=4, beta=0.5, iterations=1, rounds=rounds)


def maml_micro(rounds: int = 15) -> MamlWorkload:
    g = torch.Generator().manual_seed(1)
    k, shots = 8, 4
    support = (torch.randn(k, shots, 64, generator=g), torch.randn(k, shots, 1, generator=g))
    query = (torch.randn(k, shots, 64, generator=g), torch.randn(k, shots, 1, generator=g))
    return MamlWorkload(f"micro: 121-tensor MLP, K={k} tasks × {shots}+{shots} shots, L=2", mlp121,
                        nn.functional.mse_loss, support, query, inner_steps=2, lr=1e-2, rounds=rounds)


def maml_depth(rounds: int = 3) -> MamlWorkload:
    """DepthNet with BatchNorm in eval mode (func.MAML refuses training BatchNorm: the tasks'
    trajectories cannot share running statistics), K = 2 tasks of 4 support + 4 query images."""
    from depth_recipes.losses import DepthLoss

    batches = _depth_batches(2)
    k = 2
    images = torch.cat([b["image"] for b in batches]).reshape(2, k, 4, 3, 128, 128)
    depths = torch.cat([b["depth"] for b in batches]).reshape(2, k, 4, 1, 128, 128)
    loss = DepthLoss()
    return MamlWorkload(f"realistic: DepthNet resnet18 (BatchNorm eval), 128², K={k} tasks × 4+4 images, L=1",
                        lambda: depthnet(train=False), lambda p, t: loss(p, t),
                        (images[0], depths[0]), (images[1], depths[1]), inner_steps=1, lr=1e-3, rounds=rounds)
