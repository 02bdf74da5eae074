"""DepthNet: a timm ``features_only`` encoder with a Monodepth2-style decoder.

The decoder is sized from the encoder's ``feature_info`` (never hard-coded): starting from the
deepest feature it runs one block per 2× of the encoder's largest reduction (5 for ResNets and
ConvNeXts, whose deepest feature is at 1/32): 3×3 conv + ELU, bilinear 2× upsampling, concat of
the encoder feature at that scale where there is one, 3×3 conv + ELU, with (256, 128, 64, 32,
16) channels. A 3×3 conv + sigmoid gives disparity, and monodepth2's ``disp_to_depth`` metric
depth in [min_depth, max_depth], at the input resolution.

The pieces a timm-based depth model shares (`create_encoder`, `init_head_bias`, ...) are here for
`depth_recipes.dpt`; `build_factory_model` builds a user's own model (``model.factory``).
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import math
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .standin import resolve_pretrained_path

__all__ = ["DepthNet", "disp_to_depth", "depth_to_disp", "DECODER_CHANNELS", "check_depth_range", "create_encoder",
           "init_head_bias", "register_normalization", "load_factory", "build_factory_model"]

DECODER_CHANNELS = (256, 128, 64, 32, 16)
"""The widths of the decoder's blocks, the coarsest first (an encoder reducing by 2^k uses the last k)."""


def disp_to_depth(disp: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """Monodepth2's mapping of a sigmoid output to depth: 1 / (1/max + (1/min − 1/max)·disp)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


def depth_to_disp(depth: float, min_depth: float, max_depth: float) -> float:
    """The sigmoid output that `disp_to_depth` maps to ``depth`` (its inverse)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth - min_disp) / (max_disp - min_disp)


def replicate_pad(x: Tensor, pad: int) -> Tensor:
    """``F.pad(x, (pad,) * 4, mode="replicate")`` of a B × C × H × W tensor, made of slices and
    concatenations: the same values, and a backward (slice and cat) that ``torch.compile``
    lowers, where inductor's ``replication_pad2d_backward`` fails a stride assertion."""
    rows = x.shape[:-2]
    x = torch.cat([x[..., :1, :].expand(*rows, pad, x.shape[-1]), x,
                   x[..., -1:, :].expand(*rows, pad, x.shape[-1])], dim=-2)
    return torch.cat([x[..., :1].expand(*x.shape[:-1], pad), x, x[..., -1:].expand(*x.shape[:-1], pad)], dim=-1)


class ReplicatePadConv2d(nn.Conv2d):
    """A 3×3 conv over a replicate-padded input: ``nn.Conv2d(..., padding=1,
    padding_mode="replicate")`` as explicit padding before a conv with ``padding=0`` (the same
    function and the same state_dict keys), so the decoder compiles."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(in_channels, out_channels, 3, padding=0)

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(replicate_pad(x, 1))


def check_depth_range(min_depth: float, max_depth: float, init_depth: float | None = None) -> None:
    """Refuse an output range that cannot hold, or an ``init_depth`` outside it."""
    if not 0 < min_depth < max_depth:
        raise ValueError(f"Invalid depth range: min_depth={min_depth}, max_depth={max_depth}")
    if init_depth is not None and not min_depth < init_depth < max_depth:
        raise ValueError(f"Invalid init_depth: {init_depth} (must lie in ({min_depth}, {max_depth}))")


def init_head_bias(bias: Tensor, init_depth: float, min_depth: float, max_depth: float) -> None:
    """Set a sigmoid head's bias so that the untrained network predicts ``init_depth`` everywhere."""
    disp = depth_to_disp(init_depth, min_depth, max_depth)
    nn.init.constant_(bias, math.log(disp / (1 - disp)))


def register_normalization(net: nn.Module, encoder: nn.Module) -> None:
    """``net.mean`` and ``net.std``: the timm ``encoder``'s input normalisation, as buffers."""
    import timm

    config = timm.data.resolve_data_config({}, model=encoder)
    net.register_buffer("mean", torch.tensor(config["mean"]).view(1, 3, 1, 1), persistent=False)
    net.register_buffer("std", torch.tensor(config["std"]).view(1, 3, 1, 1), persistent=False)


def create_encoder(encoder: str, *, pretrained: bool = False, pretrained_path: str | os.PathLike | None = None,
                   layer_scale: tuple[str, float] | None = None, **kwargs) -> nn.Module:
    """``timm.create_model(encoder, **kwargs)``, its name checked and its weights loaded from a local file.

    ``pretrained_path`` (a file, or ``"standin"``) is loaded through timm (its checkpoint filters
    apply: a ViT's position embedding is resampled to ``img_size``); ``layer_scale`` is
    ``(timm's keyword, initial γ)``, refused in one line by an encoder without layer scale.
    """
    import timm

    if layer_scale is not None and not 0 < layer_scale[1] < float("inf"):
        raise ValueError(f"Invalid layer_scale_init: {layer_scale[1]}")
    if not timm.is_model(encoder.split(".")[0]):  # "resnet50.a1_in1k": architecture.tag
        close = difflib.get_close_matches(encoder, timm.list_models(), n=5)
        raise ValueError(f"Unknown encoder {encoder!r}; close timm names: {close} "
                         "(timm.list_models() lists all)")
    pretrained_path = resolve_pretrained_path(pretrained_path, encoder)  # "standin": the cached stand-in
    if layer_scale is not None:
        kwargs[layer_scale[0]] = layer_scale[1]
    if pretrained_path is not None:
        path = Path(pretrained_path)
        if not path.is_file():
            raise FileNotFoundError(f"Encoder weights file not found: {path}")
        kwargs["pretrained_cfg_overlay"] = dict(file=str(path))
    try:
        return timm.create_model(encoder, pretrained=pretrained or pretrained_path is not None, **kwargs)
    except TypeError as error:
        if layer_scale is None or layer_scale[0] not in str(error):
            raise
        raise ValueError(f"Invalid layer_scale_init for {encoder!r}: it has no layer scale ({error})") from None
    except Exception as error:  # a truncated, foreign or mismatched weights file
        if pretrained_path is None:
            raise
        raise ValueError(f"Could not load encoder weights from {pretrained_path}: {error}") from error


class ConvELU(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(ReplicatePadConv2d(in_channels, out_channels), nn.ELU(inplace=True))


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
        self.head = ReplicatePadConv2d(in_ch, 1)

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
            (`depth_recipes.standin`, made and cached on first use).
        min_depth: the lower end of the output range, in metres.
        max_depth: the upper end of the output range, in metres.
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
        super().__init__()
        check_depth_range(min_depth, max_depth, init_depth)
        layer_scale = None if layer_scale_init is None else ("ls_init_value", layer_scale_init)
        self.encoder = create_encoder(encoder, pretrained=pretrained, pretrained_path=pretrained_path,
                                      layer_scale=layer_scale, features_only=True)
        info = self.encoder.feature_info
        self.decoder = DepthDecoder(info.channels(), info.reduction())
        if init_depth is not None:
            init_head_bias(self.decoder.head.bias, init_depth, min_depth, max_depth)
        register_normalization(self, self.encoder)
        self.encoder_name = encoder
        self.min_depth, self.max_depth = min_depth, max_depth

    def forward(self, image: Tensor) -> Tensor:
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"Expected images shaped B × 3 × H × W, got {tuple(image.shape)}")
        features = self.encoder((image - self.mean) / self.std)
        # Under autocast the head gives bf16/fp16 disparity; depth = 1/(…) is taken in the network's
        # own dtype (its buffers'), so bf16's 8-bit mantissa does not round the depths.
        disp = self.decoder(features).to(self.mean.dtype)
        if disp.shape[-2:] != image.shape[-2:]:
            disp = F.interpolate(disp, size=image.shape[-2:], mode="bilinear", align_corners=False)
        return disp_to_depth(disp, self.min_depth, self.max_depth)


# ---- your own model (model.factory) ---------------------------------------------------------------
_FILE_MODULES: dict[Path, ModuleType] = {}


def load_factory(spec: str) -> Callable[..., nn.Module]:
    """The callable ``"package.module:function"`` (or ``"path/to/file.py:function"``) names.

    A dotted module is imported from ``sys.path``; where its top package is not found there, the
    current directory is tried too (as ``python -m`` and Hydra's ``_target_`` would find it: the
    console script's ``sys.path`` lacks it). A ``.py`` path is loaded from that file, once per
    process. Every failure is a ``ValueError`` of one line.
    """
    module_name, colon, attribute = spec.partition(":")
    if not colon or not module_name or not attribute:
        raise ValueError(f"{spec!r} is not 'package.module:function' (or 'path/to/file.py:function')")
    if module_name.endswith(".py"):
        module = _file_module(Path(module_name))
    else:
        if not all(part.isidentifier() for part in module_name.split(".")):
            raise ValueError(f"{module_name!r} is not a dotted module name (a file path ends in .py)")
        module = _import(module_name)
    target: Any = module
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise ValueError(f"{module_name} has no {attribute!r}")
        target = getattr(target, part)
    if not callable(target):
        raise ValueError(f"{module_name}:{attribute} is a {type(target).__name__}, not a callable")
    return target


def _import(name: str) -> ModuleType:
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as error:
        top, cwd = name.split(".")[0], os.getcwd()
        if error.name != top or cwd in sys.path:
            raise ValueError(f"cannot import {name}: {_first_line(error)}") from None
        sys.path.append(cwd)  # after the installed packages: it adds modules, shadows none
        return _import(name)
    except Exception as error:  # its own import fails: a syntax error, a missing dependency
        raise ValueError(f"cannot import {name}: {type(error).__name__}: {_first_line(error)}") from None


def _file_module(path: Path) -> ModuleType:
    path = path.resolve()
    if path in _FILE_MODULES:
        return _FILE_MODULES[path]
    if not path.is_file():
        raise ValueError(f"no such file: {path}")
    name = f"depth_recipes_factory_{len(_FILE_MODULES)}_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look their module up there
    try:
        spec.loader.exec_module(module)
    except Exception as error:
        del sys.modules[name]
        raise ValueError(f"cannot load {path}: {type(error).__name__}: {_first_line(error)}") from None
    _FILE_MODULES[path] = module
    return module


def build_factory_model(spec: str, factory_args: Mapping[str, Any] | None = None) -> nn.Module:
    """``load_factory(spec)(**factory_args)``, which must be an ``nn.Module`` (else a ValueError)."""
    factory = load_factory(spec)
    try:
        model = factory(**dict(factory_args or {}))
    except TypeError as error:  # keyword arguments it does not take (its own TypeErrors read alike)
        raise ValueError(f"{spec}(**model.factory_args) raised TypeError: {_first_line(error)}") from None
    if not isinstance(model, nn.Module):
        raise ValueError(f"{spec} returned a {type(model).__name__}, not a torch.nn.Module")
    return model


def _first_line(error: BaseException) -> str:
    lines = str(error).splitlines()
    return lines[0] if lines else type(error).__name__
