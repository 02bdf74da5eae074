"""reptile-opt: Reptile meta-learning as a torch.optim optimizer wrapper."""

from ._wrapper import StepOutcome
from .accumulation import GradientAccumulation
from .errors import NonFiniteError
from .fomaml import FirstOrderMAML
from .lerp_sgd import LerpSGD
from .reptile import ReptileOptimizer
from .tasks import FineGrainedTasks

__all__ = ["ReptileOptimizer", "FineGrainedTasks", "GradientAccumulation", "LerpSGD", "NonFiniteError",
           "FirstOrderMAML", "StepOutcome"]
__version__ = "0.1.0"
