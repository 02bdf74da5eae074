"""The tiny recipe runs the depth tests share: test_resnet (timm's 0.4M-parameter ResNet) on
32 × 32 renders of a 3-room replica, one epoch per stage."""

from __future__ import annotations

TINY = {
    "model.encoder": "test_resnet",
    "data.train": "synthetic/replica",
    "data.test": ["synthetic/va"],
    "data.size": [32, 32],
    "data.options": {"synthetic/replica": {"environments": 3, "views_per_environment": 8},
                     "synthetic/va": {"environments": 2, "views_per_environment": 3}},
    "meta.epochs": 1, "meta.batch_size": 4, "meta.inner_steps": 2,
    "pretrain.epochs": 1, "pretrain.batch_size": 4,
    "train.epochs": 1, "train.batch_size": 4,
    "grad_accum.epochs": 1, "grad_accum.steps": 2,
    "checkpoint_every": 3,
    "device": "cpu",
}
