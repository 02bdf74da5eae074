"""DepthNet: a timm ``features_only`` encoder with a Monodepth2-style decoder.

The decoder is sized from the encoder's ``feature_info`` (never hard-coded): starting from the
deepest feature it runs one block per 2× of the encoder's largest reduction (5 for ResNets and
ConvNeXts, whose deepest feature is at 1/32): 3×3 conv + ELU, bilinear 2× upsampling, concat of
the encoder feature at that scale where there is one, 3×3 conv + ELU, with (256, 128, 64, 32,
16) channels. A 3×3 conv + sigmoid gives disparity, and monodepth2's ``disp_to_depth`` metric
depth in [min_depth, max_depth], at the input resolution.
"""

from __future__ import annotations

import difflib
import math
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .standin import resolve_pretrained_path

__all__ = ["DepthNet", "disp_to_depth", "depth_to_disp", "DECODER_CHANNELS"]

DECODER_CHANNELS = (256, 128, 64, 32, 16)


def disp_to_depth(disp: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """Monodepth2's mapping of a sigmoid output to depth: 1 / (1/max + (1/min − 1/max)·disp)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


def depth_to_disp(depth: float, min_depth: float, max_depth: float) -> float:
    """The sigmoid output that :func:`disp_to_depth` maps to ``depth`` (its inverse)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth - min_disp) / (max_disp - min_disp)


class ConvELU(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(nn.Conv2d(in_channels, out_channels, 3, padding=1, padding_mode="replicate"),
                         nn.ELU(inplace=True))


class DepthDecoder(nn.Module):
    def __init__(self, channels: list[int], reductions: list[int]) -> None:
        super().__init__()
        depth = round(math.log2(max(reductions)))
        if 2**depth != max(reductions):
            raise ValueError(f"Encoder reductions {reductions} do not end on a power of two")
        widths = DECODER_CHANNELS[-depth:] if depth <= len(DECODER_CHANNELS) else (
            DECODER_CHANNELS[:1] * (depth - len(DECODER_CHANNELS)) + DECODER_CHANNELS)
        skip_at = {r: i for i, r in enumerate(reductions)}
        self.skips: list[int | None] = []
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        in_ch = channels[-1]
        for block, width in enumerate(widths):
            out_reduction = max(reductions) // 2 ** (block + 1)
            skip = skip_at.get(out_reduction)
            self.skips.append(skip)
            self.up.append(ConvELU(in_ch, width))
            self.fuse.append(ConvELU(width + (channels[skip] if skip is not None else 0), width))
            in_ch = width
        self.head = nn.Conv2d(in_ch, 1, 3, padding=1, padding_mode="replicate")

    def forward(self, features: list[Tensor]) -> Tensor:
        x = features[-1]
        for up, fuse, skip in zip(self.up, self.fuse, self.skips, strict=True):
            x = F.interpolate(up(x), scale_factor=2, mode="bilinear", align_corners=False)
            if skip is not None:
                feature = features[skip]
                if feature.shape[-2:] != x.shape[-2:]:  # inputs not divisible by the reduction
                    x = F.interpolate(x, size=feature.shape[-2:], mode="bilinear", align_corners=False)
                x = torch.cat([x, feature], dim=1)
            x = fuse(x)
        return torch.sigmoid(self.head(x))


class DepthNet(nn.Module):
    """Metric depth from an RGB image in [0, 1], shaped B × 3 × H × W → B × 1 × H × W.

    Args:
        encoder: a timm model name that supports ``features_only`` (resnet18/34/50/101,
            convnext_atto … convnext_large, and others).
        pretrained: load timm's pretrained weights (needs the model hub; our machines have none).
        pretrained_path: a local weights file (a state_dict saved by ``torch.save`` or a
            ``.safetensors`` file of the full timm model) loaded into the encoder through timm;
            ``"standin"``: the locally made ImageNet stand-in for ``encoder``
            (:mod:`depth_recipes.standin`, made and cached on first use).
        min_depth, max_depth: the output range, in metres.
        init_depth: the depth (metres) the untrained network predicts everywhere: the head's
            bias is set so that sigmoid(bias) maps to it (its weights keep their random init).
            ``None`` keeps PyTorch's init, whose sigmoid(0) maps to ≈ 2·min_depth — far from
            most scenes, so a short budget goes into learning the global offset first.
        layer_scale_init: the initial layer-scale γ of encoders that have one (timm's
            ``ls_init_value``; ConvNeXts). timm's 1e-6 starts every residual block switched off,
            which plain-SGD inner steps barely grow; ``None`` keeps timm's default. Encoders
            without layer scale reject it.
    """

    def __init__(self, encoder: str = "resnet50", *, pretrained: bool = False,
                 pretrained_path: str | os.PathLike | None = None, min_depth: float = 0.1,
                 max_depth: float = 10.0, init_depth: float | None = None,
                 layer_scale_init: float | None = None) -> None:
        import timm

        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(f"Invalid depth range: min_depth={min_depth}, max_depth={max_depth}")
        if init_depth is not None and not min_depth < init_depth < max_depth:
            raise ValueError(f"Invalid init_depth: {init_depth} (must lie in ({min_depth}, {max_depth}))")
        if layer_scale_init is not None and not 0 < layer_scale_init < float("inf"):
            raise ValueError(f"Invalid layer_scale_init: {layer_scale_init}")
        if not timm.is_model(encoder.split(".")[0]):  # "resnet50.a1_in1k": architecture.tag
            close = difflib.get_close_matches(encoder, timm.list_models(), n=5)
            raise ValueError(f"Unknown encoder {encoder!r}; close timm names: {close} "
                             "(timm.list_models() lists all)")
        pretrained_path = resolve_pretrained_path(pretrained_path, encoder)  # "standin": the cached stand-in
        kwargs = {} if layer_scale_init is None else {"ls_init_value": layer_scale_init}
        if pretrained_path is not None:
            path = Path(pretrained_path)
            if not path.is_file():
                raise FileNotFoundError(f"Encoder weights file not found: {path}")
            kwargs["pretrained_cfg_overlay"] = dict(file=str(path))
        try:
            self.encoder = timm.create_model(encoder, features_only=True,
                                             pretrained=pretrained or pretrained_path is not None, **kwargs)
        except TypeError as error:
            if layer_scale_init is None:
                raise
            raise ValueError(f"Invalid layer_scale_init for {encoder!r}: it has no layer scale ({error})") from None
        except Exception as error:  # a truncated, foreign or mismatched weights file
            if pretrained_path is None:
                raise
            raise ValueError(f"Could not load encoder weights from {pretrained_path}: {error}") from error
        info = self.encoder.feature_info
        self.decoder = DepthDecoder(info.channels(), info.reduction())
        if init_depth is not None:
            disp = depth_to_disp(init_depth, min_depth, max_depth)
            nn.init.constant_(self.decoder.head.bias, math.log(disp / (1 - disp)))
        config = timm.data.resolve_data_config({}, model=self.encoder)
        self.register_buffer("mean", torch.tensor(config["mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(config["std"]).view(1, 3, 1, 1), persistent=False)
        self.encoder_name = encoder
        self.min_depth, self.max_depth = min_depth, max_depth

    def forward(self, image: Tensor) -> Tensor:
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"Expected images shaped B × 3 × H × W, got {tuple(image.shape)}")
        features = self.encoder((image - self.mean) / self.std)
        disp = self.decoder(features)
        if disp.shape[-2:] != image.shape[-2:]:
            disp = F.interpolate(disp, size=image.shape[-2:], mode="bilinear", align_corners=False)
        return disp_to_depth(disp, self.min_depth, self.max_depth)
