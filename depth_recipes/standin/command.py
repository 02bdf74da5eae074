"""``depth-recipes pretrain-encoder`` (registered in depth_recipes/cli.py)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from .cache import cache_dir, make_standin
from .pretraining import read_standin_report
from .settings import DEFAULTS, StandinSettings

__all__ = ["add_pretrain_encoder_parser", "run_pretrain_encoder"]


def add_pretrain_encoder_parser(commands: argparse._SubParsersAction) -> None:
    """Add ``pretrain-encoder`` to the ``depth-recipes`` subcommands (an argparse subparsers object)."""
    defaults = argparse.Namespace(**{f.name: f.default for f in dataclasses.fields(StandinSettings)})
    command = commands.add_parser(
        "pretrain-encoder", help="make (or reuse) an ImageNet stand-in encoder: timm weights pretrained on "
        "procedural 2D shape/texture/colour classification (docs/standin.md); prints the weights path",
        epilog="use it as model.pretrained_path=FILE, or model.pretrained_path=standin for the cached default")
    command.add_argument("--encoder", required=True, help="a timm model name, e.g. resnet18 or convnext_atto")
    command.add_argument("--out", help=f"the weights file (default: the cache, {cache_dir()})")
    command.add_argument("--size", type=int, help=f"image size (default {defaults.size})")
    command.add_argument("--steps", type=int, help="optimizer steps (default: " + ", ".join(
        f"{d['steps']} for {'ConvNeXts' if family == 'convnext' else 'other encoders'}"
        for family, d in DEFAULTS.items()) + ")")
    command.add_argument("--seed", type=int, help=f"seed (default {defaults.seed})")


def run_pretrain_encoder(args: argparse.Namespace) -> None:
    """``depth-recipes pretrain-encoder``: progress and the accuracy on stderr, the path on stdout
    (a `StandinError` is answered in one line by the command line)."""
    settings = {k: getattr(args, k) for k in ("size", "steps", "seed") if getattr(args, k) is not None}
    path = make_standin(args.encoder, out=args.out, **settings)
    report = read_standin_report(path)
    print(f"{path.name}: held-out accuracy {report['accuracy']:.3f} (chance {report['chance']:.3f})",
          file=sys.stderr)
    print(path)
