"""The torch.func layer: per-task vmapped Reptile, MAML and first-order MAML."""

from .maml import AUTO_CHUNK_BYTES, MAML
from .optimizers import FunctionalOptimizer, adam, sgd
from .reptile import BatchedReptile
from .tasks import per_sample_tasks, split_support_query

__all__ = ["BatchedReptile", "MAML", "AUTO_CHUNK_BYTES", "FunctionalOptimizer", "sgd", "adam", "per_sample_tasks",
           "split_support_query"]
