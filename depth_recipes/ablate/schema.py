"""The grid file: its schema (OmegaConf structured configs, as ``RecipeConfig``) and its expansion.

``GridSpec`` and its entries are what a grid file may say; OmegaConf checks the keys and their
types, and `parse_grid` turns its errors into one line naming the file, the entry and the
valid keys. The expansion (methods and variants, compute matching, the cross product, explicit
cells) then resolves every cell's config through ``create_recipe``, so a bad key, dataset or
value is an error before anything runs.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from ..recipes import compute_matched_overrides, create_recipe, list_recipes
from ..recipes.config import ConfigError, _yaml_problem, flatten_overrides

__all__ = ["GridError", "GridSpec", "MethodSpec", "CellSpec", "CompareSpec", "Method", "Cell", "Grid",
           "TREATED_RECIPES", "parse_grid", "load_grid"]

TREATED_RECIPES = ("meta_only", "meta_init")  # the rows the paper reports as "+Meta"
"""The recipes compared with a baseline in the tables (the paper's "+Meta" rows)."""


class GridError(ConfigError):
    """A grid file that cannot be expanded into cells; the message names the file and entry."""


# ---- the schema --------------------------------------------------------------------------------
# `| None` everywhere: a key left out (or null) is "not given", which the expansion tells apart.
@dataclass
class MethodSpec:
    """An entry of ``methods:``: a recipe with preset, overrides and variants, or a compute match."""

    name: str | None = None  # the registry name; default supervised with match:
    id: str | None = None  # the cell folders' key (default: name, or name-preset)
    label: str | None = None  # the row's name in the tables (default: the id)
    preset: str | None = None
    overrides: dict[str, Any] | None = None
    variants: dict[str, Any] | None = None  # {variant: overrides (+ label)}
    match: str | None = None  # a method id: a supervised run of its compute


@dataclass
class CellSpec:
    """An entry of ``cells:``: one run beside (or instead of) the cross product."""

    method: str | None = None  # a methods: id
    recipe: str | None = None  # or a registry name (with preset, label)
    preset: str | None = None
    label: str | None = None
    encoder: str | None = None  # a timm name or an encoders: label; axes the grid lists once default to that value
    train: str | None = None
    seed: int | None = None
    overrides: dict[str, Any] | None = None


@dataclass
class CompareSpec:
    """An entry of ``compare:``: the Δ% rows of a treated method against its baselines."""

    treated: str = ""
    baselines: list[str] | None = None  # default: every other method


@dataclass
class GridSpec:
    """The grid file's top-level keys, as read (names, lists and mappings); `parse_grid` checks it against
    this structure and resolves it into a `Grid`.
    """
    name: str | None = None
    description: str = ""
    methods: list[Any] | None = None  # names or MethodSpec mappings
    encoders: list[Any] | None = None  # the model axis: timm names or {factory, factory_args, label} mappings
    train: list[str] | None = None
    test: list[str] | None = None
    seeds: list[int] | None = None
    overrides: dict[str, Any] | None = None
    cells: list[Any] | None = None  # CellSpec mappings
    compare: list[Any] | None = None  # CompareSpec mappings
    error_variance: bool = False
    panels: int = 3


# Older grid files name the methods ``recipes:``; both keys are read, never both at once.
LEGACY_KEYS = {"recipes": "methods"}
LIST_KEYS = ("methods", "encoders", "train", "test", "seeds", "cells", "compare")


def _keys(spec: type) -> list[str]:
    return [f.name for f in dataclasses.fields(spec)]


def _structured(spec: type, entry: Any, where: str):
    """``entry`` (a mapping) checked against the dataclass ``spec``; a GridError naming ``where``."""
    if not isinstance(entry, Mapping):
        raise GridError(f"{where} must be a mapping ({', '.join(_keys(spec))}), got {type(entry).__name__}")
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(spec), dict(entry)))
    except ConfigKeyError as error:
        key = str(error.key)
        valid = _keys(spec) + (list(LEGACY_KEYS) if spec is GridSpec else [])
        close = difflib.get_close_matches(key, valid, n=1)
        hint = f" (did you mean {LEGACY_KEYS.get(close[0], close[0])!r}?)" if close else ""
        raise GridError(f"{where}: unknown key {key!r}{hint}; valid: {', '.join(_keys(spec))}") from None
    except (OmegaConfBaseException, TypeError) as error:  # TypeError: a list where a mapping belongs
        key = getattr(error, "full_key", "") or ""
        message = str(getattr(error, "msg", error)).splitlines()[0]
        raise GridError(f"{where}: {key + ': ' if key else ''}{message}") from None


# ---- the expanded grid ------------------------------------------------------------------------
@dataclass(frozen=True)
class Method:
    """A row of the tables: a recipe with its preset and overrides, or a compute-matched DSL."""

    id: str  # folder key, unique in the grid
    label: str  # the row's name in the tables
    recipe: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    match: str | None = None  # id of the method whose gradient steps and images this one matches


@dataclass(frozen=True)
class Cell:
    """One run: a method on an encoder, a training set and a seed; tested on every test set."""

    method: Method
    encoder: str
    train: str
    seed: int
    overrides: Mapping[str, Any]  # the resolved overrides create_recipe(method.recipe, ...) takes

    @property
    def name(self) -> str:
        return "__".join([self.method.id, _slug(self.encoder), _slug(self.train), f"seed{self.seed}"])

    def recipe(self):
        """The cell's resolved recipe (config and stages)."""
        return create_recipe(self.method.recipe, overrides=self.overrides)


@dataclass
class Grid:
    """A parsed grid (`parse_grid`, `load_grid`): its methods, the cells to run, the test sets, the
    (treated, baseline) method pairs the tables compare, and the grid file's mapping as `source`.
    """
    name: str
    description: str
    methods: list[Method]
    cells: list[Cell]
    test: list[str]
    comparisons: list[tuple[str, str]]  # (treated id, baseline id)
    error_variance: bool = False
    panels: int = 3
    source: Mapping[str, Any] = field(default_factory=dict)

    def method(self, method_id: str) -> Method:
        return next(m for m in self.methods if m.id == method_id)


AXIS_KEYS = ("model.encoder", "data.train", "data.test", "seed")  # set by the grid's axes, never by overrides
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def _check_id(method_id: str, where: str) -> str:
    """A method id names cell folders: one path component of letters, digits, ``_.-``."""
    if not _ID.fullmatch(method_id) or ".." in method_id:
        raise GridError(f"{where}: invalid id {method_id!r} (it names cell folders: letters, digits, _ . - only, "
                        "no path separators)")
    return method_id


def _axis_overrides(overrides: Mapping[str, Any], where: str, axes: str) -> None:
    for key in AXIS_KEYS:
        if key in overrides:
            raise GridError(f"{where}: overrides sets {key}, which the grid's axes set; use {axes} instead")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", str(text)).strip("-")


def _overrides(value: Mapping[str, Any] | None) -> dict[str, Any]:
    return flatten_overrides(dict(value)) if value else {}


def _methods(entries: list, where: str) -> list[Method]:
    """``methods:`` expanded: a registry name, or a MethodSpec mapping (variants: a method each)."""
    methods: list[Method] = []
    for index, entry in enumerate(entries):
        at = f"{where}: methods[{index}]"
        spec: MethodSpec = _structured(MethodSpec, {"name": entry} if isinstance(entry, str) else entry, at)
        name = spec.name or ("supervised" if spec.match is not None else None)
        if name is None:
            raise GridError(f"{at} names no recipe (name: ...)")
        if name not in list_recipes():
            raise GridError(f"{at}: unknown recipe {name!r}; valid: {', '.join(list_recipes())}")
        if spec.match is not None and name != "supervised":
            raise GridError(f"{at}: match: makes a compute-matched supervised run, not {name!r}")
        overrides = _overrides(spec.overrides)
        if spec.preset is not None:
            overrides["preset"] = spec.preset
        base_id = _check_id(spec.id or (name if spec.preset is None else f"{name}-{spec.preset}"), at)
        base_label = spec.label or base_id
        if spec.variants is None:
            methods.append(Method(base_id, base_label, name, overrides, spec.match))
            continue
        if not spec.variants:
            raise GridError(f"{at}: variants must be a non-empty mapping {{variant: overrides}}")
        for variant, extra in spec.variants.items():
            if extra is not None and not isinstance(extra, Mapping):
                raise GridError(f"{at}: variants.{variant} must be a mapping of overrides (and label:), got "
                                f"{extra!r}")
            extra = dict(extra or {})
            label = str(extra.pop("label", f"{base_label} ({variant})"))
            methods.append(Method(f"{base_id}-{_slug(variant)}", label, name, {**overrides, **_overrides(extra)},
                                  spec.match))
    ids, labels = [m.id for m in methods], [m.label for m in methods]
    for method in methods:
        if ids.count(method.id) > 1:
            raise GridError(f"{where}: two methods have the id {method.id!r}; give one an id:")
        if labels.count(method.label) > 1:
            raise GridError(f"{where}: two methods have the label {method.label!r}; give one a label:")
        if method.match is not None and method.match not in ids:
            raise GridError(f"{where}: {method.id} matches {method.match!r}, which is not a method id of the "
                            f"grid ({', '.join(ids)})")
        if method.match == method.id:
            raise GridError(f"{where}: {method.id} cannot match itself")
    return methods


def _resolve(method: Method, methods: Mapping[str, Method], axes: dict[str, Any], shared: Mapping[str, Any],
             cell_overrides: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The overrides of one cell: shared < method < cell < axes < compute matching."""
    overrides = {**shared, **method.overrides, **cell_overrides, **axes}
    if method.match is not None:
        target = methods[method.match]
        if target.match is not None:
            raise GridError(f"{where}: {method.id} matches {target.id}, itself compute-matched")
        reference = create_recipe(target.recipe, overrides=_resolve(target, methods, axes, shared,
                                                                    cell_overrides, where))
        overrides.update(compute_matched_overrides(reference.config, reference.stages()))
    return overrides


def _normalized(source: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The old ``recipes:`` key as ``methods:``, single values as lists, empty lists refused."""
    source = dict(source)
    for old, new in LEGACY_KEYS.items():
        if old in source:
            if new in source:
                raise GridError(f"{where}: both {old}: and {new}: (the same list; keep {new}:)")
            source[new] = source.pop(old)
    for key in LIST_KEYS:
        value = source.get(key)
        if value is not None and not isinstance(value, list):
            source[key] = [value]
        elif value == []:
            raise GridError(f"{where}: {key} is empty")
    return source


def _check_unique(values: list, key: str, where: str) -> None:
    """An axis lists each value once: a second copy would double its cells' rows in every output."""
    seen: list = []
    for value in values:
        if value in seen:
            raise GridError(f"{where}: {key} lists {value!r} twice")
        seen.append(value)


MODEL_KEYS = ("factory", "factory_args", "label")
"""The keys of an ``encoders:`` entry that names an own model instead of a timm encoder."""


def _models(entries: list, where: str) -> dict[str, dict[str, Any]]:
    """The model axis (``encoders:``) as label → the overrides that select the model: a timm name
    (``model.encoder``), or a mapping ``{factory, factory_args, label}`` (``model.factory`` and
    ``model.factory_args``, labelled by ``label``, default the factory's path)."""
    models: dict[str, dict[str, Any]] = {}
    for index, entry in enumerate(entries):
        at = f"{where}: encoders[{index}]"
        if isinstance(entry, str):
            label, axis = entry, {"model.encoder": entry}
        elif isinstance(entry, Mapping):
            unknown = sorted(str(k) for k in entry if k not in MODEL_KEYS)
            if unknown:
                raise GridError(f"{at}: unknown key {unknown[0]!r} (an own model takes {', '.join(MODEL_KEYS)})")
            factory, args = entry.get("factory"), entry.get("factory_args") or {}
            if not isinstance(factory, str) or not factory.strip():
                raise GridError(f"{at}: an own model needs factory: 'package.module:function' (a timm encoder is "
                                f"its name alone), got {factory!r}")
            if not isinstance(args, Mapping):
                raise GridError(f"{at}: factory_args must be a mapping of keyword arguments, got {args!r}")
            label = entry.get("label", factory)
            if not isinstance(label, str) or not _slug(label):
                raise GridError(f"{at}: label must be a non-empty name, got {label!r}")
            axis = {"model.factory": factory, "model.factory_args": dict(args)}
        else:
            raise GridError(f"{at}: {entry!r} is neither a timm encoder's name nor an own model "
                            "({factory: 'package.module:function', factory_args: {...}, label: ...})")
        if label in models:
            raise GridError(f"{where}: encoders lists {label!r} twice")
        models[label] = axis
    return models


def _check_encoders(names: list, where: str) -> None:
    """Unknown encoders at parse time (each cell would fail alone otherwise)."""
    names = [n for n in dict.fromkeys(names) if n is not None]
    if not names:
        return
    import timm  # only here: the rest of grid parsing needs no model code

    for name in names:
        if not isinstance(name, str) or not timm.is_model(name.split(".")[0]):
            close = difflib.get_close_matches(str(name), timm.list_models(), n=3)
            raise GridError(f"{where}: unknown encoder {name!r}{f' (close: {close})' if close else ''}; "
                            "timm.list_models() lists all")


def _check_types(source: Mapping[str, Any], where: str) -> None:
    """YAML's `no`, `"yes"` or `1` are not booleans here, nor `abc` a count: refused, not coerced."""
    if "error_variance" in source and not isinstance(source["error_variance"], bool):
        raise GridError(f"{where}: error_variance must be true or false, got {source['error_variance']!r}")
    if "panels" in source and (isinstance(source["panels"], bool) or not isinstance(source["panels"], int)
                               or source["panels"] < 0):
        raise GridError(f"{where}: panels must be a count of images (an integer ≥ 0), got {source['panels']!r}")


def parse_grid(source: Mapping[str, Any], where: str = "grid") -> Grid:
    """A grid from its parsed YAML mapping; every cell's config is resolved (and so checked) here."""
    if not isinstance(source, Mapping):
        raise GridError(f"{where} must hold a mapping (methods:, encoders:, train:, test:, seeds:, ...)")
    _check_types(source, where)
    spec: GridSpec = _structured(GridSpec, _normalized(source, where), where)
    methods = _methods(spec.methods or [], where)
    by_id = {m.id: m for m in methods}
    test = list(spec.test or [])
    if not test:
        raise GridError(f"{where} names no test datasets (test: [...])")
    encoders, trains, seeds = list(spec.encoders or []), list(spec.train or []), list(spec.seeds or [])
    for key, values in (("test", test), ("encoders", encoders), ("train", trains), ("seeds", seeds)):
        _check_unique(values, key, where)
    shared = _overrides(spec.overrides)
    _axis_overrides(shared, where, "encoders:, train:, test:, seeds:")
    for method in methods:
        _axis_overrides(method.overrides, f"{where}: method {method.id}", "the grid's encoders:, train:, test:, seeds:")
    models = _models(encoders, where)
    encoders = list(models)  # the labels: a cell's encoder, its folder name's and the tables' word for the model
    timm_names = [label for label, axis in models.items() if "model.encoder" in axis]
    _check_encoders([*timm_names, *(c.get("encoder") for c in spec.cells or []
                                    if isinstance(c, Mapping) and c.get("encoder") not in models)], where)

    checked: dict[tuple, dict[str, Any]] = {}  # the seed changes nothing else: check each config once

    def make(method: Method, encoder: str, train: str, seed: int, extra: Mapping[str, Any], at: str) -> Cell:
        key = (method.id, encoder, train, json.dumps(extra, sort_keys=True, default=str))
        if key not in checked:
            axes = {**models.get(encoder, {"model.encoder": encoder}), "data.train": train, "data.test": test,
                    "seed": seed}
            try:
                overrides = _resolve(method, by_id, axes, shared, extra, at)
                create_recipe(method.recipe, overrides=overrides)
            except GridError:
                raise
            except ConfigError as error:
                raise GridError(f"{at} ({method.id}, {encoder}, {train}): {error}") from None
            checked[key] = overrides
        return Cell(method, encoder, train, seed, {**checked[key], "seed": seed})

    cells: list[Cell] = []
    if encoders and trains and seeds:
        if not methods:
            raise GridError(f"{where} names no methods")
        # Seeds outermost: a grid cut short still has every method of its first seeds.
        cells += [make(m, e, t, s, {}, where) for s in seeds for e in encoders for t in trains for m in methods]
    elif (encoders or trains or seeds) and spec.cells is None:
        missing = [k for k, v in (("encoders", encoders), ("train", trains), ("seeds", seeds)) if not v]
        raise GridError(f"{where}: the cross product needs encoders:, train: and seeds: ({', '.join(missing)} "
                        "missing), or list cells:")
    for index, entry in enumerate(spec.cells or []):
        at = f"{where}: cells[{index}]"
        cell: CellSpec = _structured(CellSpec, entry, at)
        if cell.method is not None:
            if cell.method not in by_id:
                raise GridError(f"{at}: unknown method {cell.method!r}; the grid's methods: "
                                f"{', '.join(by_id) or 'none'}")
            method = by_id[cell.method]
        elif cell.recipe is not None:
            named = {"name": cell.recipe, **{k: getattr(cell, k) for k in ("preset", "label")
                                             if getattr(cell, k) is not None}}
            method = _methods([named], at)[0]
            if method.id in by_id and by_id[method.id] != method:
                raise GridError(f"{at}: method id {method.id!r} clashes with a methods: entry; name it there")
            by_id.setdefault(method.id, method)
            if method not in methods:
                methods.append(method)
        else:
            raise GridError(f"{at} names neither method: (a methods: id) nor recipe: (a registry name)")
        _axis_overrides(_overrides(cell.overrides), at, "the cell's encoder:, train:, seed: (test: is the grid's)")
        axes: dict[str, Any] = {}
        for key, values in (("encoder", encoders), ("train", trains), ("seed", seeds)):
            if getattr(cell, key) is not None:
                axes[key] = getattr(cell, key)
            elif len(values) == 1:
                axes[key] = values[0]
            else:
                raise GridError(f"{at} sets no {key}: (the grid lists {len(values)}, so it cannot default)")
        cells.append(make(method, axes["encoder"], axes["train"], axes["seed"], _overrides(cell.overrides), at))
    if not cells:
        raise GridError(f"{where} has no cells: give methods:, encoders:, train:, seeds: (their cross product) "
                        "or cells:")
    names: dict[str, Cell] = {}
    unique = []
    for cell in cells:
        if cell.name in names:
            if names[cell.name].overrides != cell.overrides:
                raise GridError(f"{where}: two different cells share the folder {cell.name}")
            continue
        names[cell.name] = cell
        unique.append(cell)
    used = {c.method.id for c in unique}
    methods = [m for m in methods if m.id in used]
    return Grid(name=spec.name or where, description=spec.description.strip(), methods=methods, cells=unique,
                test=test, comparisons=_comparisons(spec.compare, methods, where),
                error_variance=spec.error_variance, panels=spec.panels, source=dict(source))


def _comparisons(entries: list | None, methods: list[Method], where: str) -> list[tuple[str, str]]:
    """(treated, baseline) id pairs: ``compare: [{treated: id, baselines: [ids]}]``, or by default
    every meta_only/meta_init method against every other method."""
    ids = [m.id for m in methods]
    if entries is None:
        treated = [m.id for m in methods if m.recipe in TREATED_RECIPES]
        return [(t, b) for t in treated for b in ids if b not in treated]
    pairs = []
    for index, entry in enumerate(entries):
        at = f"{where}: compare[{index}]"
        spec: CompareSpec = _structured(CompareSpec, entry, at)
        if not spec.treated:
            raise GridError(f"{at} must be a mapping {{treated: id, baselines: [ids]}}")
        if spec.baselines == []:
            raise GridError(f"{at}: baselines is empty")
        baselines = spec.baselines or [i for i in ids if i != spec.treated]
        for name in [spec.treated, *baselines]:
            if name not in ids:
                raise GridError(f"{at}: {name!r} is not a method id of the grid ({', '.join(ids)})")
        pairs += [(spec.treated, b) for b in baselines]
    return pairs


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (YAML keeps the last silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


BOOLEAN_KEYS = ("error_variance",)
"""The grid file's true/false keys: YAML 1.1's other words for a boolean (yes, no, on, off) are refused there."""


def _check_boolean_words(text: str, where: str) -> None:
    """Refuse ``error_variance: yes`` (or no, on, off): YAML reads them as booleans, the grid takes
    only true or false, as `parse_grid` refuses a quoted ``"yes"``."""
    node = yaml.compose(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader)
    if not isinstance(node, yaml.MappingNode):
        return
    for key_node, value_node in node.value:
        if (isinstance(key_node, yaml.ScalarNode) and key_node.value in BOOLEAN_KEYS
                and isinstance(value_node, yaml.ScalarNode) and value_node.tag == "tag:yaml.org,2002:bool"
                and value_node.value.lower() not in ("true", "false")):
            raise GridError(f"{where}: {key_node.value} must be true or false, got {value_node.value!r}")


def load_grid(path: str | os.PathLike) -> Grid:
    """Parse a grid YAML file (docs/ablation.md)."""
    path = Path(path)
    if not path.is_file():
        raise GridError(f"Grid file not found: {path}")
    text = path.read_text()
    try:
        source = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader)
        _check_boolean_words(text, str(path))
    except yaml.YAMLError as error:
        raise GridError(f"Could not parse {path}: {_yaml_problem(error)}") from None
    return parse_grid(source, str(path))
