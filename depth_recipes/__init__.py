"""Single-image depth prediction on reptile_opt: DepthNet (timm CNN encoders, a Monodepth2-style
decoder) and DPTDepthNet (timm ViTs, a DPT head), the evaluation protocol, datasets, recipes."""

from .dpt import DPTDepthNet
from .models import DepthNet

__all__ = ["DepthNet", "DPTDepthNet"]
