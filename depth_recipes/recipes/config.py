"""Recipe configs resolved: the schema (`config_schema`) and presets (`presets`) merged with YAML and
dotted ``key=value`` overrides, checked, and written back as YAML.

OmegaConf does the parsing and type checking (values parse as YAML; an unknown key or a value
of the wrong type is an error); this module turns its errors into one line that names the
closest valid keys, and fills the values the paper derives from others (``None`` in the schema).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from .config_schema import (
    DECODERS,
    OPTIMIZERS,
    PRECISIONS,
    PRESETS,
    SCHEDULES,
    ConfigError,
    DataConfig,
    DistributedConfig,
    GradAccumConfig,
    LossConfig,
    MetaConfig,
    ModelConfig,
    RecipeConfig,
    StageConfig,
    dataset_cap,
)
from .presets import AUTHORS_PRESET, BENCH_PRESET, BENCH_RECIPE

__all__ = ["ModelConfig", "DataConfig", "MetaConfig", "StageConfig", "GradAccumConfig", "LossConfig",
           "DistributedConfig", "RecipeConfig", "ConfigError", "PRESETS", "build_config", "config_to_yaml",
           "load_config", "config_from_yaml", "config_changes", "flat_keys", "flatten_overrides", "dataset_cap",
           "parse_overrides", "test_only_datasets"]

MIN_IMAGE_SIDE = 8
"""The smallest ``data.size`` side: on fewer pixels the metrics degenerate (one median-scaled
pixel scores AbsRel 0 and δ1 100 %)."""


def flat_keys(node: Any = None, prefix: str = "") -> list[str]:
    """Every dotted key of a RecipeConfig (``data.options`` entries aside)."""
    node = asdict(RecipeConfig()) if node is None else node
    keys = []
    for key, value in node.items():
        dotted = f"{prefix}{key}"
        keys.append(dotted)
        if isinstance(value, dict) and dotted != "data.options":
            keys += flat_keys(value, dotted + ".")
    return keys


def _one_line(error: OmegaConfBaseException | TypeError, key: str) -> str:
    message = str(error).splitlines()[0]
    if isinstance(error, ConfigKeyError):
        close = difflib.get_close_matches(key, flat_keys(), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else "; `depth-recipes show RECIPE` lists the keys"
        return f"Unknown config key {key!r}{hint}"
    return f"Invalid value for {key}: {message}" if key else message


def parse_overrides(overrides: Iterable[str] | Mapping[str, Any]) -> dict[str, Any]:
    """``["a.b=1", ...]`` (values parsed as YAML) or a mapping, as ``{"a.b": 1, ...}``."""
    if overrides is None:
        return {}
    if isinstance(overrides, Mapping):  # nested sections as dotted keys: an unknown key is named as itself
        return flatten_overrides(overrides)
    if isinstance(overrides, (str, bytes)):  # iterating would give its characters
        raise ConfigError(f"Invalid overrides: {overrides!r} (expected a list of key=value strings or a mapping, "
                          f"e.g. [{overrides!r}])")
    parsed: dict[str, Any] = {}
    for item in overrides:
        if not isinstance(item, str) or "=" not in item or not item.split("=", 1)[0].strip():
            raise ConfigError(f"Invalid override {item!r}: expected key=value (e.g. train.epochs=3)")
        try:
            tree = OmegaConf.to_container(OmegaConf.from_dotlist([item]))  # values parse as YAML
        except Exception as error:  # OmegaConf's errors and YAML's scanner errors
            hint = " (quote the whole key=value: the shell splits values at spaces)" if " " not in item and \
                any(c in item for c in "[{") else ""
            if "unexpected ':'" in _yaml_problem(error):  # {a:1}: YAML reads a key only before ': '
                hint = " (YAML needs a space after each ':' of a mapping: {a: 1}; quote the whole key=value)"
            raise ConfigError(f"Invalid override {item!r}: {_yaml_problem(error)}{hint}") from None
        parsed.update(flatten_overrides(tree))
    return parsed


def _merge(config, dotted: Mapping[str, Any]):
    """``config`` with the dotted keys set: one merge of one patch (each merge copies the whole
    config, and configs resolve at every cell of a grid); on an error, `_merge_each` names the key."""
    try:
        patch = OmegaConf.create({})
        for key, value in dotted.items():
            OmegaConf.update(patch, key, value, force_add=True)
        return OmegaConf.merge(config, patch)
    except (OmegaConfBaseException, TypeError):  # TypeError: a list's item set as a key (data.size.0=32)
        return _merge_each(config, dotted)


def _merge_each(config, dotted: Mapping[str, Any]):
    """`_merge` one key at a time: the reference it is tested against, and the path that names the
    key an error is about."""
    for key, value in dotted.items():
        try:
            patch = OmegaConf.create({})
            OmegaConf.update(patch, key, value, force_add=True)
            config = OmegaConf.merge(config, patch)
        except (OmegaConfBaseException, TypeError) as error:
            raise ConfigError(_one_line(error, key)) from None
    return config


def _check(config: RecipeConfig) -> None:
    choices = {"preset": (config.preset, PRESETS), "meta.mode": (config.meta.mode, ("same", "fresh")),
               "train.optimizer": (config.train.optimizer, OPTIMIZERS),
               "pretrain.optimizer": (config.pretrain.optimizer, OPTIMIZERS),
               "train.schedule": (config.train.schedule, SCHEDULES),
               "pretrain.schedule": (config.pretrain.schedule, SCHEDULES),
               "distributed.mode": (config.distributed.mode, ("synced", "local")),
               "data.test_split": (config.data.test_split, ("test", "val")),
               "grad_accum.setting": (config.grad_accum.setting, (1, 2)),
               "on_nonfinite": (config.on_nonfinite, ("raise", "skip")),
               "model.decoder": (config.model.decoder, DECODERS),
               "precision": (config.precision, PRECISIONS)}
    for key, (value, valid) in choices.items():
        if value not in valid:
            raise ConfigError(f"Invalid {key}: {value!r} (valid: {', '.join(map(str, valid))})")
    positive = {"meta.epochs": config.meta.epochs, "meta.inner_steps": config.meta.inner_steps,
                "meta.batch_size": config.meta.batch_size, "train.batch_size": config.train.batch_size,
                "pretrain.batch_size": config.pretrain.batch_size, "checkpoint_every": config.checkpoint_every,
                "train.accumulation_steps": config.train.accumulation_steps,
                "pretrain.accumulation_steps": config.pretrain.accumulation_steps,
                "grad_accum.steps": config.grad_accum.steps}
    for key, value in positive.items():
        if value < 1:
            raise ConfigError(f"Invalid {key}: {value} (must be ≥ 1)")
    for key, value in {"train.epochs": config.train.epochs, "pretrain.epochs": config.pretrain.epochs,
                       "grad_accum.epochs": config.grad_accum.epochs, "data.num_workers": config.data.num_workers,
                       "eval_every": config.eval_every}.items():
        if value < 0:
            raise ConfigError(f"Invalid {key}: {value} (must be ≥ 0)")
    _check_device(config.device)
    _check_model(config.model)
    if len(config.data.size) != 2 or min(config.data.size) < 1:
        raise ConfigError(f"Invalid data.size: {config.data.size} (expected [H, W] of positive ints)")
    if min(config.data.size) < MIN_IMAGE_SIDE:
        raise ConfigError(f"Invalid data.size: {config.data.size} (each side at least {MIN_IMAGE_SIDE} pixels: on "
                          "fewer the metrics degenerate, one median-scaled pixel scoring AbsRel 0)")
    for key, value in {"data.train_limit": config.data.train_limit, "data.test_limit": config.data.test_limit}.items():
        if value is not None and value < 1:
            raise ConfigError(f"Invalid {key}: {value} (a positive count, or null for all)")
    rates = {"meta.inner_lr": config.meta.inner_lr, "meta.meta_lr": config.meta.meta_lr, "train.lr": config.train.lr,
             "train.weight_decay": config.train.weight_decay, "train.min_lr": config.train.min_lr,
             "pretrain.lr": config.pretrain.lr, "pretrain.weight_decay": config.pretrain.weight_decay,
             "pretrain.min_lr": config.pretrain.min_lr, "grad_accum.lr": config.grad_accum.lr,
             "loss.smoothness_weight": config.loss.smoothness_weight}
    for key, value in rates.items():
        if value is not None and not 0 <= value < float("inf"):
            raise ConfigError(f"Invalid {key}: {value} (must be finite and ≥ 0)")
    for section in ("train", "pretrain"):
        stage = getattr(config, section)
        if stage.schedule == "cosine" and stage.min_lr > stage.lr:  # the schedule would raise the lr
            raise ConfigError(f"Invalid {section}.min_lr: {stage.min_lr} is above {section}.lr {stage.lr} "
                              "(the cosine schedule decays from lr to min_lr)")
    if not 0 <= config.seed < 2**63:  # torch.manual_seed and the checkpoints take 64-bit seeds
        raise ConfigError(f"Invalid seed: {config.seed} (expected an integer in [0, 2**63))")
    if not config.data.test:
        raise ConfigError("Invalid data.test: name at least one test dataset")
    twice = next((name for i, name in enumerate(config.data.test) if name in config.data.test[:i]), None)
    if twice is not None:
        raise ConfigError(f"Invalid data.test: {twice} is named twice (each test set once)")
    from ..data import list_datasets

    for name in [config.data.train, *config.data.test]:
        if name not in list_datasets():
            raise ConfigError(f"Unknown dataset {name!r}; valid: {', '.join(list_datasets())}")
    test_only = test_only_datasets()
    if config.data.train in test_only:
        trainable = ", ".join(n for n in list_datasets() if n not in test_only)
        raise ConfigError(f"Invalid data.train: {config.data.train} is a test-only dataset (it has no training "
                          f"split); train on one of: {trainable}")
    for name, options in config.data.options.items():  # a misspelled name would be ignored
        if name not in list_datasets():
            close = _closest(name, list_datasets())
            hint = f" (did you mean {close!r}?)" if close else ""
            raise ConfigError(f"Unknown dataset {name!r} in data.options{hint}; valid: {', '.join(list_datasets())}")
        if not isinstance(options, Mapping):
            raise ConfigError(f"Invalid data.options.{name}: {options!r} (expected a mapping of loader options)")
        _check_options(name, options)


def _loader_keywords(name: str) -> set[str] | None:
    """The keyword arguments dataset ``name``'s loader takes (``data.options.NAME``), None where its
    factory takes any (a dataset registered by the user with ``**kwargs``)."""
    import inspect

    from ..data import _REGISTRY, datasets, synthetic

    # The built-in factories forward their **kwargs to these loaders (depth_recipes/data/__init__.py).
    forwarded: dict[str, tuple[list[Any], set[str]]] = {
        "nyuv2": ([datasets.NYUv2LabeledDataset, datasets.FolderDataset], {"format"}),
        "hypersim": ([datasets.HypersimDataset], set()), "replica": ([datasets.SimSINDataset], set()),
        "hm3d": ([datasets.SimSINDataset], set()), "va": ([datasets.VADataset], set()),
        "folder": ([datasets.FolderDataset], set()),
        **{f"synthetic/{preset}": ([synthetic.SyntheticDataset], {"preset"}) for preset in synthetic.PRESETS}}
    loaders, keys = forwarded.get(name, ([_REGISTRY[name]], set()))
    for loader in loaders:
        parameters = inspect.signature(loader).parameters.values()
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
            return None
        keys |= {p.name for p in parameters if p.kind is not inspect.Parameter.VAR_POSITIONAL}
    return keys - {"split", "preset"}


def _closest(key: object, names: Iterable[str]) -> str | None:
    """The name closest to a mistyped ``key`` (difflib), for a "did you mean" hint."""
    close = difflib.get_close_matches(str(key), sorted(names), n=1)
    return close[0] if close else None


def _check_options(name: str, options: Mapping[str, Any]) -> None:
    """Every key of ``data.options.NAME`` is one its loader takes: checked for every named dataset,
    those the run does not train or test on too (a later `eval` would meet the typo)."""
    keywords = _loader_keywords(name)
    if keywords is None:
        return
    for key in options:
        if key not in keywords:
            close = _closest(key, keywords)
            hint = f"did you mean {close!r}? " if close else ""
            raise ConfigError(f"Invalid data.options.{name}: {name}'s loader takes no {key!r} ({hint}it takes: "
                              f"{', '.join(sorted(keywords))})")


def _check_device(name: str) -> None:
    """A device name torch parses (``auto`` aside), not the data-less meta device; whether it is
    available is the run's question (`training.runtime.resolve_device`)."""
    if name == "auto":
        return
    import torch

    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"Invalid device: {name!r} (valid: auto, cpu, cuda, cuda:N, mps)") from None
    if device.type == "meta":
        raise ConfigError(f"Invalid device: {name!r} (the meta device holds no data; valid: auto, cpu, cuda, cuda:N, "
                          "mps)")


# timm's ViT arguments that count something: at least one.
_COUNTED_ENCODER_ARGS = ("depth", "num_heads", "embed_dim", "patch_size")


# The timm modules of the ViTs the DPT head takes, and the class their entrypoints build (the
# hybrid and DeiT ones: VisionTransformer with another patch embedding, or a subclass taking its
# arguments); other modules' models are checked when they are built.
_VIT = ("timm.models.vision_transformer", "VisionTransformer")
_VIT_CLASSES = {"timm.models.vision_transformer": _VIT, "timm.models.vision_transformer_hybrid": _VIT,
                "timm.models.deit": _VIT, "timm.models.eva": ("timm.models.eva", "Eva")}
# timm.create_model's own keyword arguments, which do not reach the class.
_CREATE_MODEL_ARGS = {"pretrained_cfg", "pretrained_cfg_overlay", "checkpoint_path", "cache_dir", "pretrained_strict",
                      "scriptable", "exportable", "no_jit"}
# What the DPT head sets itself (depth_recipes/dpt.py).
_DPT_SET = {"img_size": "data.size", "num_classes": "model.decoder=dpt (a head of its own)",
            "dynamic_img_size": "model.decoder=dpt (test images at their own size)",
            "init_values": "model.layer_scale_init"}


def _encoder_arguments(encoder: str) -> tuple[str, set[str]] | None:
    """(the class, its keyword arguments) of the timm ViT ``encoder`` names, None where it is not
    one of `_VIT_CLASSES`' (building it then says what it takes)."""
    import importlib
    import inspect

    import timm

    if not timm.is_model(encoder):
        return None
    module = timm.models.model_entrypoint(encoder).__module__
    if module not in _VIT_CLASSES:
        return None
    where, name = _VIT_CLASSES[module]
    parameters = inspect.signature(getattr(importlib.import_module(where), name).__init__).parameters.values()
    keywords = {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)} - {"self"}
    return name, keywords | _CREATE_MODEL_ARGS


def _check_encoder_args(args: Mapping[str, Any], encoder: str) -> None:
    """``model.encoder_args`` that timm would apply as given: keys that are arguments of the
    encoder's class, values given (timm drops null ones), none the DPT head sets itself
    (``img_size``: ``data.size``), counts of at least one."""
    for key, value in args.items():
        if not str(key).isidentifier():
            hint = ""
            if ":" in str(key):
                name, _, given = str(key).partition(":")
                hint = f"; YAML reads `{key}` without a space as one key with no value: write {{{name}: {given}}}"
            raise ConfigError(f"Invalid model.encoder_args key {key!r}: not an argument name{hint}")
        if value is None:
            raise ConfigError(f"Invalid model.encoder_args.{key}: null (timm drops null arguments, so it would not "
                              "apply; give it a value or leave it out)")
        if key in _DPT_SET:
            raise ConfigError(f"Invalid model.encoder_args.{key}: {_DPT_SET[key]} sets it; leave it out")
        if key in _COUNTED_ENCODER_ARGS and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
            raise ConfigError(f"Invalid model.encoder_args.{key}: {value!r} (a count: an integer ≥ 1)")
    known = _encoder_arguments(encoder) if args else None
    if known is not None:
        name, keywords = known
        for key in args:
            if key not in keywords:
                close = _closest(key, keywords)
                hint = f"; did you mean {close!r}?" if close else ""
                raise ConfigError(f"Invalid model.encoder_args key {key!r}: {encoder} (timm {name}) takes no such "
                                  f"argument{hint}")


def _check_encoder(name: str) -> None:
    """``model.encoder`` is a timm architecture (``resnet50.a1_in1k``: architecture.tag), as the
    run's model builder requires: a typo is refused at show, naming the closest names."""
    import timm

    if not timm.is_model(name.split(".")[0]):
        close = difflib.get_close_matches(name, timm.list_models(), n=5)
        raise ConfigError(f"Invalid model.encoder: Unknown encoder {name!r}; close timm names: {close} "
                          "(timm.list_models() lists all)")


def _check_model(model: ModelConfig) -> None:
    """The model keys that go together: a factory builds the whole model, so DepthNet's own keys are refused."""
    if model.factory is None:
        if model.factory_args:
            raise ConfigError("Invalid model.factory_args: they are model.factory's arguments, and no model.factory "
                              "is set")
        if model.encoder_args and model.decoder != "dpt":
            raise ConfigError("Invalid model.encoder_args: they apply to model.decoder=dpt (timm ViTs)")
        _check_encoder(model.encoder)
        _check_encoder_args(model.encoder_args, model.encoder)
        return
    module, colon, function = model.factory.partition(":")
    if not colon or not module.strip() or not all(part.isidentifier() for part in function.split(".")):
        raise ConfigError(f"Invalid model.factory: {model.factory!r} (expected 'package.module:function' or "
                          "'path/to/file.py:function')")
    from ..models import load_factory

    try:
        load_factory(model.factory)  # imported, not called: its module, file and function exist
    except ValueError as error:
        raise ConfigError(f"Invalid model.factory={model.factory}: {error}") from None
    foreign = {"model.decoder": model.decoder != "monodepth2", "model.pretrained": model.pretrained,
               "model.pretrained_path": model.pretrained_path is not None,
               "model.layer_scale_init": model.layer_scale_init is not None,
               "model.encoder_args": bool(model.encoder_args)}
    for key, given in foreign.items():
        if given:
            raise ConfigError(f"Invalid {key} with model.factory: the factory builds the whole model (pass what it "
                              "needs in model.factory_args)")


def test_only_datasets() -> set[str]:
    """The datasets with no training split (VA, and the synthetic presets that stand for test sets)."""
    from ..data.synthetic import PRESETS as SYNTHETIC

    return {"va", *(f"synthetic/{name}" for name, preset in SYNTHETIC.items() if preset.test_only)}


def _layer_scale(flat: Mapping[str, Any]) -> float | None:
    bench_convnext = flat.get("preset") == "bench" and "convnext" in str(flat.get("model.encoder")) and \
        flat.get("model.factory") is None
    return 1.0 if bench_convnext else None  # timm's 1e-6 starts every block switched off


# The values the paper ties to others (None in the schema): key -> (the keys it follows, its value
# from a flat config). A resolved config.yaml holds them filled in.
DERIVED: dict[str, tuple[tuple[str, ...], Any]] = {
    "model.max_depth": (("data.train",), lambda flat: dataset_cap(flat["data.train"])),
    "meta.inner_lr": (("model.encoder",), lambda flat: 5e-4 if "convnext" in str(flat["model.encoder"]) else 1e-3),
    "grad_accum.lr": (("grad_accum.steps",), lambda flat: 3e-4 * flat["grad_accum.steps"]),
    "model.layer_scale_init": (("model.encoder", "preset", "model.factory"), _layer_scale),
}


def _derive(config: RecipeConfig) -> RecipeConfig:
    """Fill the values the paper ties to others (written into config.yaml resolved)."""
    flat = flatten_overrides(asdict(config))
    for key, (_, value) in DERIVED.items():
        if flat[key] is None:
            section, name = key.split(".")
            setattr(getattr(config, section), name, value(flat))
    return config


def _rederived(file_keys: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``file_keys`` (a --config file) without the derived values that a resolved config.yaml holds
    only because they were derived from keys the overrides now change (a run's config.yaml with
    another ``model.encoder``: that encoder's ``meta.inner_lr``); a value the user had set is kept."""
    kept = dict(file_keys)
    base = flatten_overrides(asdict(RecipeConfig()))
    for key, (inputs, value) in DERIVED.items():
        if key not in file_keys or key in overrides:
            continue
        changed = [k for k in inputs if k in overrides and overrides[k] != file_keys.get(k, base.get(k))]
        if not changed:
            continue
        before = {**base, **file_keys}
        try:
            derived = value(before)
        except (KeyError, TypeError):
            continue
        if derived == file_keys[key]:
            del kept[key]
    return kept


def _check_derived(config: RecipeConfig) -> None:
    """The depth range once ``model.max_depth`` is filled: 0 < min_depth < max_depth, init_depth inside."""
    model = config.model
    if not model.min_depth > 0:
        raise ConfigError(f"Invalid model.min_depth: {model.min_depth} (must be > 0 metres)")
    if not model.min_depth < model.max_depth:
        raise ConfigError(f"Invalid model.min_depth: {model.min_depth} is not below model.max_depth {model.max_depth}")
    if model.init_depth is not None and not model.min_depth < model.init_depth < model.max_depth:
        raise ConfigError(f"Invalid model.init_depth: {model.init_depth} (must lie in (model.min_depth "
                          f"{model.min_depth}, model.max_depth {model.max_depth}))")


def build_config(recipe: str, defaults: Mapping[str, Any] | None = None,
                 overrides: Iterable[str] | Mapping[str, Any] = (), config_file: str | Path | None = None
                 ) -> RecipeConfig:
    """Resolve a recipe's config: dataclass defaults < recipe defaults < preset < file < overrides."""
    user: dict[str, Any] = {}
    given = parse_overrides(overrides)
    if config_file is not None:
        user.update(_rederived(load_yaml_overrides(config_file), given))
    user.update(given)
    if "recipe" in user and user["recipe"] != recipe:
        raise ConfigError(f"The config names recipe {user['recipe']!r}, but {recipe!r} was asked for")
    user.pop("recipe", None)
    preset = user.get("preset", "paper")
    if preset not in PRESETS:
        raise ConfigError(f"Invalid preset: {preset!r} (valid: {', '.join(PRESETS)})")
    config = OmegaConf.structured(RecipeConfig(recipe=recipe, preset=preset))
    config = _merge(config, dict(defaults or {}))
    if preset == "authors":
        config = _merge(config, AUTHORS_PRESET)
    if preset == "bench":
        config = _merge(config, {**BENCH_PRESET, **BENCH_RECIPE.get(recipe, {})})
    config = _merge(config, user)
    resolved = OmegaConf.to_object(config)
    _check(resolved)
    derived = _derive(resolved)
    _check_derived(derived)
    return derived


def _yaml_problem(error: BaseException) -> str:
    """A YAML error in one line: the problem and its line and column, then what the parser was
    reading and from where (a duplicate key: the key, its line, the mapping's line)."""
    import yaml

    if isinstance(error, yaml.MarkedYAMLError) and error.problem:
        mark, context = error.problem_mark, error.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        reading = ""
        if error.context:
            reading = f" ({error.context}" + (f" from line {context.line + 1}" if context is not None else "") + ")"
        return f"{error.problem}{where}{reading}"
    lines = str(error).splitlines()
    return lines[0] if lines else type(error).__name__


def load_yaml_overrides(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"Config file not found: {path}")
    try:
        loaded = OmegaConf.load(path)
    except Exception as error:
        raise ConfigError(f"Could not parse {path}: {_yaml_problem(error)}") from None
    if not isinstance(OmegaConf.to_container(loaded), dict):
        raise ConfigError(f"{path} must hold a mapping of config keys")
    return flatten_overrides(OmegaConf.to_container(loaded))


def flatten_overrides(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested mapping of config keys as dotted keys (``data.options`` kept whole)."""
    flat = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and dotted != "data.options":
            flat.update(flatten_overrides(value, dotted + "."))
        else:
            flat[dotted] = value
    return flat


def config_to_yaml(config: RecipeConfig) -> str:
    """`config` as YAML text (what a run folder's config.yaml holds; `config_from_yaml` reads it back)."""
    return OmegaConf.to_yaml(OmegaConf.structured(config))


def load_config(path: str | Path) -> RecipeConfig:
    """A resolved config.yaml of a run folder, back as a RecipeConfig (keys it lacks: their defaults)."""
    return _saved_config(load_yaml_overrides(path), str(path))


def config_from_yaml(text: str, where: str) -> RecipeConfig:
    """A resolved config saved as YAML text (in a checkpoint or a weights file) as a RecipeConfig."""
    try:
        tree = OmegaConf.to_container(OmegaConf.create(text))
    except Exception as error:
        raise ConfigError(f"Could not parse the config in {where}: {_yaml_problem(error)}") from None
    if not isinstance(tree, dict):
        raise ConfigError(f"The config in {where} is not a mapping of config keys")
    return _saved_config(flatten_overrides(tree), where)


def _saved_config(flat: dict[str, Any], where: str) -> RecipeConfig:
    recipe = flat.pop("recipe", None)
    if recipe is None:
        raise ConfigError(f"{where} names no recipe (an empty or foreign config)")
    config = OmegaConf.structured(RecipeConfig(recipe=recipe))
    try:
        return OmegaConf.to_object(_merge(config, flat))
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None


def config_changes(saved: RecipeConfig, wanted: RecipeConfig) -> list[str]:
    """``key: saved → wanted`` for every dotted key whose value differs."""
    old, new = flatten_overrides(asdict(saved)), flatten_overrides(asdict(wanted))
    return [f"{key}: {old.get(key)!r} → {new.get(key)!r}" for key in sorted(old.keys() | new.keys())
            if old.get(key) != new.get(key)]
