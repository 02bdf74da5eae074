"""An ImageNet stand-in: timm encoders pretrained here, on procedural 2D image classification.

The paper starts its depth networks from ImageNet-initialised encoders; our machines have no
model hub. This module makes a pretrained encoder locally instead, once, and caches it:

* the **images** are flat 2D compositions drawn by `render_batch`: one large object (one
  of `SHAPES`, filled with one of `TEXTURES`, in a warm or cool colour, see
  `COLOURS`) at a random position, rotation, scale and aspect ratio, over a smooth
  random background with up to four small clutter objects of any kind behind it;
* the **task** is to name the large object's shape × texture × colour: ``len(CLASSES)`` = 64
  classes;
* `pretrain_standin` trains the full timm classifier on a fresh stream of such images
  (AdamW, warm-up + cosine) and scores it on a held-out set drawn from another stream;
  `make_standin` caches the result as a safetensors file of the full timm model's
  ``state_dict`` (classifier included), which ``DepthNet(encoder, pretrained_path=...)``
  loads through timm's own loader for its ``features_only`` encoder;
* ``model.pretrained_path: standin`` names "the cached stand-in for model.encoder, made on
  first use": `resolve_pretrained_path`.

Nothing here renders a room, a camera or a depth map, and nothing shares a seed or a generator
with `depth_recipes.data.synthetic`: the pretraining data and task are disjoint from every
train and test preset (docs/standin.md says more).
"""

from __future__ import annotations

from .cache import STANDIN, cache_dir, make_standin, resolve_pretrained_path, standin_path
from .command import add_pretrain_encoder_parser, run_pretrain_encoder
from .images import CLASSES, COLOURS, SHAPES, TEXTURES, heldout_set, render_batch
from .pretraining import pretrain_standin, read_standin_report
from .settings import DEFAULTS, StandinError, StandinSettings

__all__ = ["StandinError", "SHAPES", "TEXTURES", "COLOURS", "CLASSES", "StandinSettings", "render_batch", "heldout_set",
           "pretrain_standin", "make_standin", "standin_path", "cache_dir", "read_standin_report",
           "resolve_pretrained_path", "STANDIN", "DEFAULTS", "add_pretrain_encoder_parser",
           "run_pretrain_encoder"]
