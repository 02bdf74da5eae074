"""Single-image depth prediction on reptile_opt: DepthNet, the evaluation protocol, datasets."""

from .models import DepthNet

__all__ = ["DepthNet"]
