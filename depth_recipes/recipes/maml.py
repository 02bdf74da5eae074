"""``maml``: first-order MAML prior learning on the depth net, then DSL (the paper's Fig. 4).

The paper compares MAML with Reptile by their loss curves but states no protocol. Ours: each
batch is split in halves inside the batch, a support half for the L inner SGD steps and a query
half whose gradient at the adapted weights θ' is the first-order meta-gradient (Finn et al.
2017, §5.2), through ``reptile_opt.fomaml.FirstOrderMAML``. The outer step is SGD with lr
β·α·L, the size of Reptile's step for the same (α, β, L) to first order, so the two algorithms
differ only in the direction they take.
"""

from __future__ import annotations

from .config import ConfigError, RecipeConfig
from .registry import register_recipe
from .stage import Stage


# The FOMAML stage takes one batch, its halves the support and query sets: Reptile's fresh batches
# per inner step, task augmentation and discarded BatchNorm statistics are not part of it.
@register_recipe("maml", "first-order MAML prior learning (support/query halves of each batch), then DSL",
                 unused=("meta.mode", "meta.augment", "meta.discard_bn_stats"))
def maml(config: RecipeConfig) -> list[Stage]:
    if config.meta.batch_size < 2:
        raise ConfigError(f"Invalid meta.batch_size: {config.meta.batch_size} (maml splits each batch into a support "
                          "and a query half: at least 2)")
    return [Stage("meta", "fomaml", config.meta.epochs, config.meta),
            Stage("supervised", "supervised", config.train.epochs, config.train, evaluated=True)]
