"""``depth-recipes``: list, show, run, eval, ablate, demo and export-pointcloud (``python -m depth_recipes``).

Expected errors (an unknown recipe, key or dataset, a value of the wrong type, a run folder of
another recipe, a missing or unreadable file: `EXPECTED_ERRORS`) exit with status 2 and
one line naming the valid choices; anything else is a bug and raises with its traceback.
Progress lines of the library (``logging``, INFO) go to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from reptile_opt import NonFiniteError

from .ablate import collect, load_grid, run_grid
from .data.io import DatasetFileError
from .demo import DemoError, run_demo
from .geometry import backproject, write_ply
from .pipeline import run_recipe
from .protocols import NonFinitePredictionError, evaluate_all, predict
from .recipes import create_recipe, list_recipes, recipe_description
from .recipes.config import ConfigError, flatten_overrides, load_yaml_overrides, parse_overrides
from .reporting import metrics_table
from .standin import StandinError, add_pretrain_encoder_parser, run_pretrain_encoder
from .training import RunFolder, build_model, create_test_dataset, load_weights, run_weights, shutdown_distributed
from .training.run_folder import WeightsFileError, assumed_config_note, stored_run_config

__all__ = ["main", "EXPECTED_ERRORS"]

# Errors of the user's input or of the machine, answered in one line: OSError (a weights file or
# dataset root not found, an --out that is a file or read-only, a full disk: see _expected, an
# OSError about none of the user's paths is a bug of ours and keeps its traceback) and
# FloatingPointError (a diverged run: NonFiniteError, DivergedError, non-finite predictions).
EXPECTED_ERRORS = (ConfigError, DatasetFileError, WeightsFileError, DemoError, StandinError, OSError,
                   FloatingPointError)
"""The errors the command line answers in one line with exit status 2 (bad input, a missing or
unreadable file, a diverged run) instead of a traceback."""

EPILOG_OVERRIDES = ("overrides are dotted key=value pairs, values parsed as YAML, e.g. "
                    "model.encoder=resnet18 data.size=[64,64] data.test=[synthetic/va,synthetic/nyu]; "
                    "`depth-recipes show RECIPE` lists every key")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="depth-recipes", description=(
        "Meta-initialization for single-image depth prediction: the paper's recipes on reptile_opt."))
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    commands.add_parser("list", help="the recipes, one a line, with a short description")

    show = commands.add_parser("show", help="a recipe's resolved config as YAML", epilog=EPILOG_OVERRIDES)
    show.add_argument("recipe")
    show.add_argument("--config", help="a YAML file of config keys, applied before the overrides")
    show.add_argument("overrides", nargs="*", metavar="key=value")

    run = commands.add_parser("run", help="train a recipe into a run folder (resumes an unfinished one)",
                              epilog=EPILOG_OVERRIDES)
    run.add_argument("recipe")
    run.add_argument("--config", help="a YAML file of config keys, applied before the overrides")
    run.add_argument("--out", required=True, help="the run folder")
    run.add_argument("overrides", nargs="*", metavar="key=value")

    evaluate = commands.add_parser("eval", help="test a run folder or a weights file on a dataset",
                                   epilog="a weights file takes its model from the config stored in it "
                                   "(model.*, data.size), else from the overrides (model.encoder=...)")
    evaluate.add_argument("run", help="a run folder, model.safetensors or checkpoint.pt")
    evaluate.add_argument("--data", required=True, help="a dataset name (depth_recipes.data.list_datasets())")
    evaluate.add_argument("--json", action="store_true", help="print the metrics as JSON")
    evaluate.add_argument("overrides", nargs="*", metavar="key=value")

    ablate = commands.add_parser("ablate", help="run a grid of recipes into cells/, results.csv, tables.md, "
                                 "report.html (resumes; docs/ablation.md)",
                                 epilog="exit status: 0 every cell finished; 1 a cell failed or was flagged (kept "
                                 "out of the tables; tables.md names them); 2 the grid cannot be read, or another "
                                 "one-line error (nothing ran); 130 interrupted")
    ablate.add_argument("grid", help="the grid YAML file")
    ablate.add_argument("--out", required=True, help="the ablation folder")
    ablate.add_argument("--workers", type=int, default=1, help="local cell processes at once (default 1)")
    ablate.add_argument("--backend", choices=("local", "ray"), default="local")
    ablate.add_argument("--ray-address", help="the Ray cluster (default: $RAY_ADDRESS, else a local instance)")
    ablate.add_argument("--threads", type=int, help="torch threads (Ray: CPUs) per cell (default: CPUs / workers; "
                        "Ray: 1)")
    ablate.add_argument("--gpus-per-cell", type=float, default=0.0, help="Ray: GPUs each cell's task requests")
    ablate.add_argument("--collect", action="store_true", help="run nothing: rebuild the outputs from the cells")

    demo = commands.add_parser("demo", help="the main job: meta_init against DSL and a compute-matched DSL")
    demo.add_argument("--out", default="runs/demo", help="the demo folder (default: runs/demo)")

    from .nerf.command import add_arguments as nerf_arguments

    nerf_arguments(commands.add_parser("nerf", help="a NeRF per depth source (none, gt, run folders) on a "
                                       "synthetic room: results.json, report.html (docs/nerf.md)"))

    export = commands.add_parser("export-pointcloud", help="a test image's predicted depth as a coloured PLY")
    export.add_argument("run", help="a run folder, model.safetensors or checkpoint.pt")
    export.add_argument("--data", required=True, help="a dataset name")
    export.add_argument("--index", type=int, default=0, help="the test image (default 0)")
    export.add_argument("--out", required=True, help="the .ply file to write")
    export.add_argument("overrides", nargs="*", metavar="key=value")
    add_pretrain_encoder_parser(commands)
    return parser


def _model_config(run: str, overrides: Sequence[str], data: str):
    """(config, weights path, note) of a run folder or a weights file, ``data`` as its test set;
    notes on stderr where an unfinished folder's checkpoint is scored or the run's test_limit
    reused; for a weights file, the note of the config it assumed (`_load_model` prints it)."""
    path = Path(run)
    user = parse_overrides(overrides)
    if path.is_dir():
        folder = RunFolder(path)
        if not folder.config.is_file() and not folder.started:
            raise ConfigError(f"{path} is not a run folder (no config.yaml)")
        folder.restore_config()  # a deleted config.yaml, from the config stored with the weights
        saved = load_yaml_overrides(folder.config)
        recipe = saved.pop("recipe", None)
        if recipe is None:
            raise ConfigError(f"{folder.config} names no recipe (an empty or foreign config)")
        weights = run_weights(path)
        if weights == folder.checkpoint:
            print(f"note: {path} is unfinished: scoring its latest checkpoint ({folder.checkpoint.name}), not final "
                  "weights", file=sys.stderr)
        if saved.get("data.test_limit") is not None and "data.test_limit" not in user:
            print(f"note: the run's data.test_limit={saved['data.test_limit']} is reused (pass "
                  "data.test_limit=null for the whole test set)", file=sys.stderr)
    elif path.is_file():  # scored as its folder would be: the run's config stored with the weights
        stored, weights = stored_run_config(path), path
        saved = {} if stored is None else flatten_overrides(dataclasses.asdict(stored))
        recipe = saved.pop("recipe", "supervised")
    else:
        raise ConfigError(f"No run folder or weights file at {path}")
    config = create_recipe(recipe, overrides={**saved, **user, "data.test": [data]}).config
    _check_dpt_size(path, saved, config)
    note = f"note: {assumed_config_note(path, stored, config, data)}" if path.is_file() else None
    return config, weights, note


def _load_model(config, weights: Path, note: str | None):
    """The model of `_model_config`'s config with its weights; then its note on stderr (after the
    weights load: a file that cannot be read is one line, the error)."""
    model = load_weights(build_model(config), weights)
    if note:
        print(note, file=sys.stderr)
    return model


def _check_dpt_size(path: Path, saved: dict, config) -> None:
    """Refuse a DPT run at a data.size other than its training one: its position embedding holds
    that size's patch grid, so the weights load into no model built for another size (a size the
    patch does not divide is refused by `build_model` first, naming the sizes it takes)."""
    trained, asked = saved.get("data.size"), list(config.data.size)
    if config.model.decoder != "dpt" or trained is None or asked == list(trained):
        return
    build_model(config)
    raise ConfigError(f"{path} is a DPT model (model.encoder={saved.get('model.encoder')}) trained at data.size="
                      f"{list(trained)}: its position embedding is built for that size, so it is evaluated at "
                      f"data.size={list(trained)} only (drop data.size={asked})")


def _protocol_words(metrics: dict) -> str:
    if metrics.get("protocol") == "cross":
        return "zero-shot (median-scaled, 10 m cap)"
    if metrics.get("protocol") == "intra":
        return "intra-dataset (no scaling)"
    return str(metrics.get("protocol", ""))


def _print_metrics(results: dict, label: str) -> None:
    for name, metrics in results.items():
        images = metrics.get("images")
        count = f", {int(images)} images" if isinstance(images, (int, float)) else ""
        print(f"{name}: {_protocol_words(metrics)}{count}; MAE and RMSE in metres, δ in %:")
        print(metrics_table({label: [metrics]}))


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "list":
        width = max(map(len, list_recipes()))
        for name in list_recipes():
            print(f"{name:<{width}}  {recipe_description(name)}")
    elif args.command == "show":
        print(create_recipe(args.recipe, config_file=args.config, overrides=args.overrides).to_yaml(), end="")
    elif args.command == "run":
        recipe = create_recipe(args.recipe, config_file=args.config, overrides=args.overrides)
        folder = RunFolder(args.out)
        finished = folder.finished and folder.holds(recipe.config)
        try:
            results = run_recipe(recipe, args.out)
        except KeyboardInterrupt:
            print(f"depth-recipes run: interrupted; the same command resumes {args.out} from its last checkpoint",
                  file=sys.stderr)
            return 130
        if finished:  # said once the folder's files were checked: a damaged one is an error, not "finished"
            print(f"{args.out} is finished: nothing to train; results in {folder.results}")
        _print_metrics(results, folder.path.resolve().name)
        print(f"run folder: {args.out} (results.json, model.safetensors, metrics.jsonl)")
    elif args.command == "eval":
        config, weights, note = _model_config(args.run, args.overrides, args.data)
        results = evaluate_all(_load_model(config, weights, note), config)
        label = Path(args.run).resolve().name if Path(args.run).is_dir() else Path(args.run).name
        print(json.dumps(results, indent=2)) if args.json else _print_metrics(results, label)
    elif args.command == "ablate":
        RunFolder(args.out)  # refuses --out ''
        grid = load_grid(args.grid)
        if args.collect:
            if not (Path(args.out) / "cells").is_dir():
                raise ConfigError(f"{args.out} holds no cells/ folder: nothing to collect (run the grid first)")
            print("\n".join(map(str, collect(grid, args.out))))
            return 0
        try:
            status = run_grid(grid, args.out, workers=args.workers, backend=args.backend,
                              ray_address=args.ray_address, threads=args.threads,
                              gpus_per_cell=args.gpus_per_cell).exit_status
        except KeyboardInterrupt:
            print(f"depth-recipes ablate: interrupted; the same command resumes {args.out}", file=sys.stderr)
            return 130
        tables = Path(args.out) / "tables.md"
        if tables.is_file():
            print(tables.read_text(), end="")
        return status
    elif args.command == "demo":
        if not args.out.strip():  # Path("") is the current directory
            raise ConfigError(f"Invalid --out {args.out!r}: name the demo's folder (default runs/demo)")
        print(run_demo(args.out))
        print(f"\nreport: {Path(args.out) / 'report.html'}; tables: {Path(args.out) / 'tables.md'}")
    elif args.command == "nerf":
        from .nerf.command import run_command

        return run_command(args)
    elif args.command == "export-pointcloud":
        _export_pointcloud(args)
    elif args.command == "pretrain-encoder":
        run_pretrain_encoder(args)
    return 0


def _export_pointcloud(args: argparse.Namespace) -> None:
    if not args.out.strip():  # Path("") is the current directory (a folder is refused when written: "Is a directory")
        raise ConfigError(f"Invalid --out {args.out!r}: name the .ply file to write (e.g. --out cloud.ply)")
    config, weights, note = _model_config(args.run, args.overrides, args.data)
    dataset = create_test_dataset(config, args.data)
    if not 0 <= args.index < len(dataset):
        raise ConfigError(f"Invalid --index {args.index}: {args.data} has {len(dataset)} test images")
    item = dataset[args.index]
    depth = predict(_load_model(config, weights, note), item["image"][None], tuple(config.data.size))[0]
    if not bool(torch.isfinite(depth).all()):  # as eval refuses it: a diverged run's NaN is no point cloud
        bad = int((~torch.isfinite(depth)).sum())
        raise NonFinitePredictionError(f"{args.run} predicts non-finite depth ({bad} of {depth.numel()} pixels of "
                                       f"{args.data} image {args.index}); its weights ({weights.name}) hold NaN or "
                                       "inf (a diverged run?), so no point cloud is written")
    points, colors = backproject(depth, item["intrinsics"], item["image"])
    if not len(points):
        raise ConfigError(f"{args.run} predicts no valid depth (none positive) for {args.data} image {args.index}: "
                          f"no point cloud is written to {args.out}")
    write_ply(args.out, points, colors)
    print(f"wrote {len(points)} points to {args.out}")


def main(argv: Sequence[str] | None = None) -> int:
    """The `depth-recipes` command line (`argv`: the arguments, default `sys.argv[1:]`).

    Returns:
        The exit status: 0, or 2 after a one-line message for an `EXPECTED_ERRORS` error.
    """
    parser = _parser()
    # key=value overrides may come before or after the options: argparse takes the ones after
    # an option as unknown arguments, so collect them here.
    args, extra = parser.parse_known_args(argv)
    if extra and (not hasattr(args, "overrides") or any(e.startswith("-") for e in extra)):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if extra:
        args.overrides = [*args.overrides, *extra]
    _log_to_stderr()
    try:
        return _dispatch(args)
    except EXPECTED_ERRORS as error:
        if not _expected(error, args):
            raise  # a bug of ours: its traceback and cause
        message = _message(error)
        print(f"depth-recipes {args.command}: error: {message}", file=sys.stderr)
        return 2
    finally:
        shutdown_distributed()  # the group it joined under torchrun, before interpreter exit can abort on it


# OSErrors of the machine, whichever file they concern: a full disk or quota, a file-size limit,
# a read-only filesystem, a failing disk, the network.
MACHINE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO, errno.ECONNREFUSED,
                  errno.ECONNRESET, errno.ETIMEDOUT, errno.ENETUNREACH, errno.EHOSTUNREACH}


def _expected(error: BaseException, args: argparse.Namespace) -> bool:
    """Whether ``error`` (one of EXPECTED_ERRORS) is the user's or the machine's, answered in one
    line. An OSError is only where our code raised it with a message (no errno: "Weights file not
    found: …"), where it is the machine's (MACHINE_ERRNOS) or where it concerns a path the user
    gave (an argument, an override's value, or below one: a run folder's files); any other is our
    own file handling going wrong, a bug."""
    if not isinstance(error, OSError) or isinstance(error, DatasetFileError) or error.errno is None:
        return True
    if error.errno in MACHINE_ERRNOS:
        return True
    given = _user_paths(args)
    for name in (error.filename, error.filename2):
        if isinstance(name, (str, Path)) and str(name):
            path = Path(name).resolve()
            if any(path == p or path.is_relative_to(p) for p in given):
                return True
    return False


def _user_paths(args: argparse.Namespace) -> list[Path]:
    """Every string the user gave (arguments, overrides' values and the --config file's, recursively)
    as a resolved path: the paths among them are the ones an expected OSError may concern."""
    import yaml

    found: list[str] = []

    def walk(value) -> None:
        if isinstance(value, str):
            found.append(value)
        elif isinstance(value, (list, tuple)):
            for item in value:
                walk(item)
        elif isinstance(value, dict):
            for item in value.values():
                walk(item)

    for key, value in vars(args).items():
        if key == "overrides":
            for override in value or []:
                raw = override.partition("=")[2]
                found.append(raw)
                try:
                    walk(yaml.safe_load(raw))
                except yaml.YAMLError:
                    pass
        elif key != "command":
            walk(value)
    config = getattr(args, "config", None)
    if config:
        try:
            walk(yaml.safe_load(Path(config).read_text()))
        except (OSError, yaml.YAMLError, UnicodeDecodeError):
            pass
    return [Path(text).resolve() for text in found if text.strip() and "\0" not in text]


def _message(error: BaseException) -> str:
    """The error's first line; an OSError as its reason and the path it concerns."""
    if isinstance(error, OSError) and error.strerror:  # str() would lead with "[Errno 28]"
        where = f": {error.filename}" if error.filename else ""
        return f"{error.strerror}{where}"
    message = str(error).splitlines()[0] if str(error) else type(error).__name__
    if isinstance(error, NonFiniteError):  # the library's message names its own arguments, not the config's
        message += "; lower meta.inner_lr or meta.meta_lr, or set on_nonfinite=skip"
    return message


def _log_to_stderr() -> None:
    """The package's INFO lines (ablate progress) as plain lines on stderr, once per process."""
    package = logging.getLogger("depth_recipes")
    if not any(isinstance(h, _StderrLines) for h in package.handlers):
        package.addHandler(_StderrLines())
        package.setLevel(logging.INFO)


class _StderrLines(logging.Handler):
    """A record's message on the current ``sys.stderr`` (looked up per record, as print does)."""

    def emit(self, record: logging.LogRecord) -> None:
        print(record.getMessage(), file=sys.stderr, flush=True)


if __name__ == "__main__":
    sys.exit(main())
