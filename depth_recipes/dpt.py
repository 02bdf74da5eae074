"""DPTDepthNet: a timm ViT with the DPT head (Ranftl et al., "Vision Transformers for Dense
Prediction", 2021), ending in DepthNet's depth mapping.

The encoder's tokens come from timm's own ``forward_intermediates`` (NCHW patch grids, plus the
prefix tokens where the readout projects them) at four blocks spread evenly over its depth, as
DPT hooks them (blocks 2, 5, 8, 11 of 12). Each is *reassembled* to one scale of the input:
readout (``"ignore"`` drops the prefix tokens; ``"project"`` concatenates the class token to
every patch token, then Linear + GELU), a 1×1 projection to (D/8, D/4, D/2, D) channels, and a
resampling of the 1/p patch grid by powers of two — a transposed conv up, a stride-2 conv down,
or none — to 1/4, 1/8, 1/16 and 1/32 (patch 16: ×4, ×2, ×1, ×½). A 3×3 conv brings every scale
to ``features`` channels; RefineNet-style fusion blocks (residual conv units, the coarser path
added, bilinear 2× up, 1×1 conv) run from 1/32 to 1/2; the head (3×3 conv, 2× up, 3×3 conv +
ReLU, 1×1 conv + sigmoid) gives disparity, and monodepth2's ``disp_to_depth`` metric depth in
[min_depth, max_depth] at the input resolution (patch 14 grids resampled to it bilinearly).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .models import check_depth_range, create_encoder, disp_to_depth, init_head_bias, register_normalization

__all__ = ["DPTDepthNet", "READOUTS", "dpt_blocks"]

READOUTS = ("ignore", "project")
"""The `readout` choices of `DPTDepthNet`: `ignore` drops the prefix tokens; `project` concatenates
the class token to every patch token, then Linear + GELU."""
SCALES = (4, 8, 16, 32)  # the reassembled feature maps' reductions (DPT's)


def dpt_blocks(depth: int) -> list[int]:
    """The four blocks DPT taps, spread evenly over ``depth`` (2, 5, 8, 11 of 12; 0, 0, 1, 1 of 2)."""
    return [math.ceil((i + 1) * depth / len(SCALES)) - 1 for i in range(len(SCALES))]


class Reassemble(nn.Module):
    """Tokens of one block (B × D × h × w, the 1/p grid) to a feature map at 1/p · 2^steps."""

    def __init__(self, embed_dim: int, channels: int, steps: int, project_readout: bool) -> None:
        super().__init__()
        self.readout = nn.Sequential(nn.Linear(2 * embed_dim, embed_dim), nn.GELU()) if project_readout else None
        self.project = nn.Conv2d(embed_dim, channels, 1)
        if steps > 0:
            self.resample: nn.Module = nn.ConvTranspose2d(channels, channels, 2**steps, stride=2**steps)
        elif steps < 0:
            self.resample = nn.Sequential(*(nn.Conv2d(channels, channels, 3, stride=2, padding=1)
                                            for _ in range(-steps)))
        else:
            self.resample = nn.Identity()

    def forward(self, tokens: Tensor, prefix: Tensor | None) -> Tensor:
        if self.readout is not None:
            b, d, h, w = tokens.shape
            patches = tokens.flatten(2).transpose(1, 2)
            readout = prefix[:, :1].expand(-1, patches.shape[1], -1)  # the class token, to every patch
            tokens = self.readout(torch.cat([patches, readout], dim=-1)).transpose(1, 2).reshape(b, d, h, w)
        return self.resample(self.project(tokens))


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """RefineNet-style fusion: the coarser path plus a residual unit of this scale's features,
    another residual unit, bilinear 2× up, a 1×1 conv."""

    def __init__(self, features: int, skip: bool) -> None:
        super().__init__()
        self.skip = ResidualConvUnit(features) if skip else None
        self.unit = ResidualConvUnit(features)
        self.out = nn.Conv2d(features, features, 1)

    def forward(self, x: Tensor, skip: Tensor | None = None) -> Tensor:
        if self.skip is not None:
            if x.shape[-2:] != skip.shape[-2:]:  # odd grids: the coarser path is one pixel off
                x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
            x = x + self.skip(skip)
        x = F.interpolate(self.unit(x), scale_factor=2, mode="bilinear", align_corners=True)
        return self.out(x)


class DPTDepthNet(nn.Module):
    """Metric depth from an RGB image in [0, 1] with a ViT and the DPT head: B × 3 × H × W → B × 1 × H × W.

    Args:
        encoder: a timm ViT name (``vit_small_patch16_224``, ``vit_base_patch16_224``,
            ``vit_small_patch14_dinov2``, the hybrid ``vit_small_r26_s32_224``, ...): a model
            with ``forward_intermediates`` and a patch embedding.
        img_size: the (H, W) its position embedding is made for (timm resamples loaded weights
            to it); other sizes divisible by the patch work too (``dynamic_img_size``).
        pretrained: as `DepthNet`'s.
        pretrained_path: as `DepthNet`'s.
        min_depth: as `DepthNet`'s.
        max_depth: as `DepthNet`'s.
        init_depth: as `DepthNet`'s.
        layer_scale_init: timm's ``init_values`` (LayerScale γ of every block); ``None`` keeps the
            architecture's own (none for the original ViTs, 1e-5 for DINOv2).
        readout: ``"project"`` (DPT's default) or ``"ignore"`` the prefix tokens; ``None``:
            project where the encoder has a class token, else ignore.
        features: the fusion width; ``None``: D/6 in multiples of 8 (64 for ViT-S, 128 for ViT-B,
            as Depth Anything's heads), at least 16.
        encoder_args: more keyword arguments for ``timm.create_model`` (``depth=4``, ``patch_size=8``).
    """

    def __init__(self, encoder: str = "vit_small_patch16_224", *, img_size: tuple[int, int] | None = None,
                 pretrained: bool = False, pretrained_path: str | os.PathLike | None = None,
                 min_depth: float = 0.1, max_depth: float = 10.0, init_depth: float | None = None,
                 layer_scale_init: float | None = None, readout: str | None = None, features: int | None = None,
                 encoder_args: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        check_depth_range(min_depth, max_depth, init_depth)
        if readout is not None and readout not in READOUTS:
            raise ValueError(f"Invalid readout: {readout!r} (valid: {', '.join(READOUTS)})")
        kwargs: dict[str, Any] = {"num_classes": 0, "dynamic_img_size": True, **dict(encoder_args or {})}
        if img_size is not None:
            kwargs["img_size"] = tuple(img_size)
        layer_scale = None if layer_scale_init is None else ("init_values", layer_scale_init)
        try:
            vit = create_encoder(encoder, pretrained=pretrained, pretrained_path=pretrained_path,
                                 layer_scale=layer_scale, **kwargs)
        except TypeError as error:  # a CNN takes no dynamic_img_size; a ViT no unknown encoder_args
            raise ValueError(f"model.decoder=dpt cannot build {encoder!r} with {sorted(kwargs)} (a timm ViT takes "
                             f"them): {str(error).splitlines()[0]}") from None
        if not (hasattr(vit, "forward_intermediates") and hasattr(vit, "patch_embed") and hasattr(vit, "blocks")):
            raise ValueError(f"model.decoder=dpt needs a timm ViT (forward_intermediates and patch tokens); "
                             f"{encoder!r} is a {type(vit).__name__}")
        prefix_tokens = getattr(vit, "num_prefix_tokens", 0)
        if readout is None:
            readout = "project" if getattr(vit, "cls_token", None) is not None else "ignore"
        if readout == "project" and not prefix_tokens:
            raise ValueError(f"Invalid readout: {encoder!r} has no class token to project (use readout='ignore')")
        self.blocks = dpt_blocks(len(vit.blocks))
        vit.prune_intermediate_layers(sorted(set(self.blocks)), prune_norm=True, prune_head=True)  # all trained
        self.encoder, self.readout = vit, readout
        ratio = vit.patch_embed.feat_ratio() if hasattr(vit.patch_embed, "feat_ratio") else vit.patch_embed.patch_size
        self.patch = (ratio, ratio) if isinstance(ratio, int) else tuple(ratio)
        dim = vit.embed_dim
        features = features or max(16, dim // 6 // 8 * 8)
        channels = [max(8, dim // 8), max(8, dim // 4), max(8, dim // 2), dim]
        # Patch p to 1/scale: 2^steps with steps = log2(p / scale) rounded (patch 14: ×4, ×2, ×1, ×½, as 16).
        steps = [round(math.log2(self.patch[0] / scale)) for scale in SCALES]
        self.reassemble = nn.ModuleList(Reassemble(dim, c, s, readout == "project")
                                        for c, s in zip(channels, steps, strict=True))
        self.layer_rn = nn.ModuleList(nn.Conv2d(c, features, 3, padding=1, bias=False) for c in channels)
        self.fusion = nn.ModuleList(FusionBlock(features, skip=i < len(SCALES) - 1) for i in range(len(SCALES)))
        self.head = nn.Sequential(
            nn.Conv2d(features, features // 2, 3, padding=1), nn.Upsample(scale_factor=2, mode="bilinear"),
            nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(32, 1, 1))
        if init_depth is not None:
            init_head_bias(self.head[-1].bias, init_depth, min_depth, max_depth)
        register_normalization(self, vit)
        self.encoder_name = encoder
        self.min_depth, self.max_depth = min_depth, max_depth

    def forward(self, image: Tensor) -> Tensor:
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"Expected images shaped B × 3 × H × W, got {tuple(image.shape)}")
        if image.shape[-2] % self.patch[0] or image.shape[-1] % self.patch[1]:
            raise ValueError(f"{self.encoder_name} takes sizes divisible by its patch {self.patch[0]}×{self.patch[1]}, "
                             f"got {image.shape[-2]}×{image.shape[-1]}")
        taken = sorted(set(self.blocks))
        out = self.encoder.forward_intermediates((image - self.mean) / self.std, indices=taken, output_fmt="NCHW",
                                                 intermediates_only=True,
                                                 return_prefix_tokens=self.readout == "project")
        by_block = dict(zip(taken, out, strict=True))
        maps = []
        for block, reassemble, layer_rn in zip(self.blocks, self.reassemble, self.layer_rn, strict=True):
            tokens, prefix = by_block[block] if self.readout == "project" else (by_block[block], None)
            maps.append(layer_rn(reassemble(tokens, prefix)))
        x = self.fusion[-1](maps[-1])
        for fusion, skip in zip(self.fusion[-2::-1], maps[-2::-1], strict=True):
            x = fusion(x, skip)
        disp = torch.sigmoid(self.head(x)).to(self.mean.dtype)  # depth in fp32 under autocast, as DepthNet's
        if disp.shape[-2:] != image.shape[-2:]:
            disp = F.interpolate(disp, size=image.shape[-2:], mode="bilinear", align_corners=False)
        return disp_to_depth(disp, self.min_depth, self.max_depth)
