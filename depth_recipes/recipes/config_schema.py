"""The recipe config's schema: one dataclass per section, the valid choices, and `ConfigError`.

Defaults are the paper's (``None``: a value the paper derives from others, filled when the
config is resolved); `depth_recipes.recipes.config` parses, checks and writes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["ModelConfig", "DataConfig", "MetaConfig", "StageConfig", "GradAccumConfig", "LossConfig",
           "DistributedConfig", "RecipeConfig", "ConfigError", "PRESETS", "DECODERS", "OPTIMIZERS", "PRECISIONS",
           "SCHEDULES", "dataset_cap"]

PRESETS = ("paper", "authors", "bench")
"""The names of the config presets."""
DECODERS = ("monodepth2", "dpt")
"""`model.decoder`: DepthNet's Monodepth2-style decoder, or the DPT head over a timm ViT."""
OPTIMIZERS = ("adamw", "adam", "sgd")
"""A supervised stage's `optimizer`."""
PRECISIONS = ("fp32", "bf16", "fp16")
"""`precision`: fp32, or autocast to bf16 / fp16 (fp16: CUDA, with a GradScaler)."""
SCHEDULES = ("constant", "cosine")
"""A supervised stage's learning-rate `schedule`."""
# Evaluation caps (docs/protocols.md): Hypersim intra-dataset 20 m, everything else 10 m.
CAPS = {"hypersim": 20.0, "synthetic/hypersim": 20.0}


class ConfigError(ValueError):
    """A bad recipe name, key or value; the message is one line a user can act on."""


@dataclass
class ModelConfig:
    """The network of a run: the timm encoder, its weights (`pretrained` from timm's hub, or a local
    `pretrained_path`, `"standin"` for the cached stand-in), the output range in metres (`max_depth`
    None: the training set's evaluation cap), the untrained network's depth (`init_depth`, None: the
    training set's median), ConvNeXt layer scale, the decoder (`monodepth2`: `DepthNet`; `dpt`: a
    DPT head over a timm ViT), or your own `factory` with its `factory_args`, and `torch.compile`.
    """

    encoder: str = "resnet50"
    pretrained: bool = False  # timm's hub weights (not reachable on our machines)
    pretrained_path: str | None = None  # local ImageNet weights for the encoder
    min_depth: float = 0.1
    max_depth: float | None = None  # None: the evaluation cap of data.train (20 m Hypersim, else 10 m)
    # The depth the untrained network predicts (the head's bias); None: the training set's median
    # valid depth (over at most 256 training images). The paper says nothing; ours.
    init_depth: float | None = None
    layer_scale_init: float | None = None  # timm's ls_init_value for ConvNeXts (None: timm's 1e-6)
    decoder: str = "monodepth2"  # monodepth2 (timm features_only CNNs) or dpt (timm ViTs; docs/models.md)
    encoder_args: dict[str, Any] = field(default_factory=dict)  # more timm.create_model kwargs (dpt)
    # Your own model: "package.module:function" (or "path/to/file.py:function") called with
    # factory_args, returning an nn.Module from images B×3×H×W to depth B×1×H×W in metres.
    factory: str | None = None
    factory_args: dict[str, Any] = field(default_factory=dict)
    compile: bool = False  # torch.compile the network for training and evaluation (paid once per process)


@dataclass
class DataConfig:
    """The datasets of a run: `train` (one name) and `test` (names), the training size [H, W], optional
    limits on the number of items, the test split (`"val"`: the synthetic presets' validation rooms),
    loader workers, and loader keyword arguments per dataset name (`options`).
    """
    train: str = "synthetic/hm3d"
    test: list[str] = field(default_factory=lambda: ["synthetic/va", "synthetic/nyu"])
    size: list[int] = field(default_factory=lambda: [256, 256])
    train_limit: int | None = None  # first N items, or all
    test_limit: int | None = None
    test_split: str = "test"  # "val": the synthetic presets' validation rooms, for pilots
    num_workers: int = 0
    # Loader keyword arguments per dataset name, e.g. {nyuv2: {root: /data/nyu}} or
    # {synthetic/replica: {environments: 6, views_per_environment: 20}}.
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class MetaConfig:
    """The meta stage (Algorithm 1's prior learning; the whole of ``meta_only``)."""

    epochs: int = 5
    inner_steps: int = 4  # L
    inner_lr: float | None = None  # α; None: 1e-3 for ResNets, 5e-4 for ConvNeXts (paper §4)
    meta_lr: float = 0.5  # β
    batch_size: int = 50  # K fine-grained tasks per meta-iteration
    mode: str = "same"  # same: one batch for the L steps (paper); fresh: a new batch per step (authors)
    augment: bool = False  # the supplement's task augmentation at every inner step
    discard_bn_stats: bool = False  # restore BatchNorm statistics after each meta-iteration (authors)


@dataclass
class StageConfig:
    """A supervised stage: ``train`` (DSL) or ``pretrain`` (the supplement's first stage)."""

    epochs: int = 15
    lr: float = 3e-4
    weight_decay: float = 0.01
    batch_size: int = 8  # unstated in the paper
    optimizer: str = "adamw"
    schedule: str = "constant"  # unstated in the paper; the authors' recipe: cosine to min_lr
    min_lr: float = 0.0
    accumulation_steps: int = 1


@dataclass
class GradAccumConfig:
    """The gradient-accumulation recipe (the supplement): `setting` 1 (an accumulating first stage of
    `epochs` epochs, then DSL) or 2 (accumulation inside DSL), `steps` batches per update, and `lr`
    (None: 3e-4 × `steps`).
    """
    setting: int = 1  # 1: an accumulating 5-epoch first stage, then DSL; 2: accumulation inside DSL
    steps: int = 4
    lr: float | None = None  # None: 3e-4 × steps (the supplement's 1.2e-3 for 4 steps)
    epochs: int = 5  # setting 1's first stage


@dataclass
class LossConfig:
    """The training loss: the weight of the second-order smoothness term added to the L2 loss (0: none; the
    authors' recipe uses 0.001).
    """
    smoothness_weight: float = 0.0  # the authors' recipe adds 0.001 × second-order smoothness


@dataclass
class DistributedConfig:
    """Under torchrun: `mode` `"synced"` (DDP averages every inner step) or `"local"`."""
    mode: str = "synced"  # under torchrun: synced (DDP every inner step) or local


@dataclass
class RecipeConfig:
    """A run's whole configuration, the structured config behind every recipe, preset, config.yaml and
    `key=value` override: the recipe and preset names, seed, device, determinism, checkpointing and
    evaluation cadence, non-finite handling, precision, and one section per concern (`model`, `data`,
    `meta`, `pretrain`, `train`, `grad_accum`, `loss`, `distributed`).
    """
    recipe: str = "supervised"
    preset: str = "paper"
    seed: int = 0
    device: str = "auto"  # auto, cpu, cuda, cuda:N, mps
    deterministic: bool = True
    checkpoint_every: int = 200  # optimizer steps between checkpoints
    eval_every: int = 0  # supervised epochs between evaluations on data.test (0: at the end only)
    # A non-finite loss or weight in any stage: "raise" (the run stops, its last checkpoint kept)
    # or "skip" the update (the meta stage: the meta-iteration) and go on.
    on_nonfinite: str = "raise"
    keep_checkpoint: bool = True  # keep checkpoint.pt (model only, no optimizer) once the run is finished
    # Every stage's forward and loss under torch.autocast (fp32 master weights): fp32, bf16, or fp16
    # (CUDA only, with a GradScaler). Evaluation runs in fp32.
    precision: str = "fp32"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    meta: MetaConfig = field(default_factory=MetaConfig)
    pretrain: StageConfig = field(default_factory=lambda: StageConfig(epochs=5, lr=1e-3, weight_decay=0.1))
    train: StageConfig = field(default_factory=StageConfig)
    grad_accum: GradAccumConfig = field(default_factory=GradAccumConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)


def dataset_cap(name: str) -> float:
    """The intra-dataset evaluation cap of a dataset, in metres."""
    return CAPS.get(name, 10.0)
