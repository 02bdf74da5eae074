"""The ``depth-recipes nerf`` command's options, and the call behind it."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..recipes.config import ConfigError
from .field_training import NerfSettings

__all__ = ["add_arguments", "run_command"]

DEFAULTS = NerfSettings()


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the `depth-recipes nerf` options to `parser` (defaults from `NerfSettings`); returns it."""
    parser.add_argument("--out", required=True, help="the NeRF folder (resumes an unfinished one)")
    parser.add_argument("--scene", default=DEFAULTS.scene, help="PRESET[:ENVIRONMENT] of synthetic/ (default: "
                        f"{DEFAULTS.scene}, its first test environment)")
    parser.add_argument("--train-views", type=int, default=DEFAULTS.train_views, help="(default %(default)s)")
    parser.add_argument("--test-views", type=int, default=DEFAULTS.test_views, help="(default %(default)s)")
    parser.add_argument("--size", type=int, nargs=2, default=list(DEFAULTS.size), metavar=("H", "W"),
                        help="render size (default %(default)s)")
    parser.add_argument("--steps", type=int, default=DEFAULTS.steps, help="(default %(default)s)")
    parser.add_argument("--depth", nargs="+", default=["none", "gt"], metavar="none|gt|RUN_DIR",
                        help="depth sources, one NeRF each (default: none gt)")
    parser.add_argument("--depth-weight", type=float, default=DEFAULTS.depth_weight,
                        help="λ of the L1 ray-distance loss (default %(default)s)")
    parser.add_argument("--seed", type=int, default=DEFAULTS.seed, help="(default %(default)s)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda (default auto)")
    return parser


def run_command(args: argparse.Namespace) -> int:
    """Run `depth-recipes nerf` (one NeRF per `--depth` source, `run_nerf`) and print the variants' PSNR,
    SSIM and depth MAE.

    Returns:
        0.

    Raises:
        ConfigError: an invalid `--device` or setting.
    """
    from .experiment import number, run_nerf

    settings = NerfSettings(scene=args.scene, train_views=args.train_views, test_views=args.test_views,
                            size=tuple(args.size), steps=args.steps, depth_weight=args.depth_weight, seed=args.seed)
    if args.device not in ("auto", "cpu") and not args.device.startswith("cuda"):
        raise ConfigError(f"Invalid --device {args.device!r} (valid: auto, cpu, cuda)")
    results = run_nerf(args.out, settings, args.depth, device=args.device)
    width = max(map(len, results))
    print(f"{'variant':<{width}}  {'PSNR':>6}  {'SSIM':>6}  {'depth MAE (m)':>13}")
    for name, r in results.items():
        print(f"{name:<{width}}  {number(r['psnr'], '6.2f'):>6}  {number(r['ssim'], '6.4f'):>6}  "
              f"{number(r['depth_mae'], '13.3f'):>13}")
    out = Path(args.out)
    print(f"results: {out / 'results.json'}; report: {out / 'report.html'}")
    return 0
