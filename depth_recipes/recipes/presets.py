"""The config presets beside the paper's defaults: the authors' public recipe and the embedded
benchmark's protocol (``preset=bench``), each as dotted overrides, with the pilots that fixed them."""

from __future__ import annotations

from typing import Any

__all__ = ["AUTHORS_PRESET", "BENCH_PRESET", "BENCH_RECIPE", "BENCH_EPOCHS", "BENCH_INNER_LR"]

# The authors' public recipe (docs/recipes.md, presets): differences from the paper's text.
AUTHORS_PRESET: dict[str, Any] = {
    "meta.mode": "fresh", "meta.inner_lr": 1e-3, "meta.meta_lr": 0.1, "meta.discard_bn_stats": True,
    "loss.smoothness_weight": 0.001,
    "train.optimizer": "adam", "train.lr": 5e-4, "train.weight_decay": 0.0, "train.schedule": "cosine",
    "train.min_lr": 1e-6,
}
"""``preset=authors``: the authors' public recipe, as overrides of the paper's defaults."""


# The embedded benchmark's protocol (docs/protocol.md): random-init encoders on a 2-core CPU, fixed
# before any reported run by pilots on the synthetic "val" split (new rooms, never the test sets).
# 2,048 HM3D-stand-in images at 48 × 48 (256 rooms × 8 views), DSL for 5 epochs (1,280 steps) of
# AdamW 1e-3 with a cosine schedule (3 epochs left the val NYU gate unmet: 0.90×), a meta stage of
# one epoch (K = 8, L = 4) at α = 3e-3 (val pilot: α = 3e-2 collapses to a constant prediction;
# 3e-3 lowers the batch loss by 24 % in the median meta-iteration), zero-shot tests on VA, NYU
# and Replica and the intra-dataset HM3D test, 240 images each.
BENCH_EPOCHS = 5
"""The bench protocol's supervised epochs (and meta_only's meta epochs)."""
BENCH_INNER_LR = 3e-3
"""The bench protocol's inner learning rate α, piloted on the validation split."""
BENCH_PRESET: dict[str, Any] = {
    "data.train": "synthetic/hm3d", "data.size": [48, 48], "data.train_limit": 2048,
    "data.test": ["synthetic/hm3d", "synthetic/va", "synthetic/nyu", "synthetic/replica"], "data.test_limit": 240,
    "data.options": {"synthetic/hm3d": {"views_per_environment": 8}, "synthetic/hypersim": {"views_per_environment": 8},
                     "synthetic/replica": {"views_per_environment": 60},  # 4 test rooms: 240 views
                     "synthetic/va": {"views_per_environment": 8},  # 30 rooms
                     "synthetic/nyu": {"views_per_environment": 4}},  # 60 rooms
    "model.encoder": "resnet18",
    "train.lr": 1e-3, "train.schedule": "cosine", "train.epochs": BENCH_EPOCHS, "train.batch_size": 8,
    "meta.epochs": 1, "meta.batch_size": 8, "meta.inner_lr": BENCH_INNER_LR,
    "pretrain.epochs": 1, "pretrain.batch_size": 8, "grad_accum.epochs": 1,
    "checkpoint_every": 256,
}
"""``preset=bench``: the embedded benchmark's protocol, as overrides (docs/protocol.md)."""
# Recipe-specific values of the bench preset: meta_only meta-learns for as many epochs as DSL.
BENCH_RECIPE: dict[str, dict[str, Any]] = {"meta_only": {"meta.epochs": BENCH_EPOCHS}}
"""Per recipe, the bench preset's own values."""
