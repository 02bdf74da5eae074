"""The run folder: its files, the config check, the lock, checkpoints, weights and results.

* ``config.yaml``: the resolved config, recipe name included;
* ``metrics.jsonl``: a row per optimizer update (``stage``, ``epoch``, ``step``, ``loss``, …),
  appended at every checkpoint; a non-finite value is written as ``null`` (strict JSON);
* ``checkpoint.pt``: the model, the stage's optimizer / scheduler / augmentation RNG states
  (``None`` at a stage boundary), the RNG states, the position in the data, the rows of
  metrics.jsonl it was written after, the resolved config and a digest of all of it;
* ``model.safetensors`` (its metadata: the resolved config and a digest of the tensors) and
  ``results.json`` when the run is finished;
* ``machine.jsonl``: a row per start or resume (rank 0's machine): time, host, CPU, threads,
  device, versions (``runtime.machine_info``), since a seed fixes the trajectory only on one kind
  of host.

Every file but the two .jsonl (appended and fsynced) is written atomically
(``depth_recipes.files``); what is read back is verified (`RunFolder.load_checkpoint`,
`RunFolder.verify_finished`, `RunFolder.read_metrics`). One process at a time
trains a folder (`RunFolder.lock`).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import logging
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file
from safetensors.torch import save as save_safetensors
from torch import nn

from ..files import atomic_write_bytes, atomic_write_text, finite_or_null, remove_stale_temporaries
from ..recipes.config import ConfigError, RecipeConfig, config_changes, config_from_yaml, config_to_yaml, load_config

logger = logging.getLogger(__name__)

__all__ = ["RunFolder", "RunFolderError", "DamagedFileError", "WeightsFileError", "SkippedUpdatesError",
           "load_weights", "run_weights", "stored_run_config", "assumed_config_note", "state_digest",
           "MAX_SKIPPED_SHARE", "SKIPPED_FIELD"]

LOCK_NAME = ".run.lock"
# The files a run writes atomically: a killed writer leaves a `.NAME.*.tmp` of one of them.
WRITTEN = ["config.yaml", "metrics.jsonl", "checkpoint.pt", "model.safetensors", "results.json"]


class WeightsFileError(ValueError):
    """A weights file that cannot be loaded into the model (truncated, foreign, another encoder's)."""


class RunFolderError(ConfigError):
    """A run folder that cannot be used as it is (in use, damaged, another run's); names the file."""


class DamagedFileError(RunFolderError):
    """A file of the run folder that is unreadable or fails its digest."""


MAX_SKIPPED_SHARE = 0.5
"""The largest share of a run's updates that may be skipped (``on_nonfinite=skip``) for its weights
to be scored; a run that skipped more fails with `SkippedUpdatesError`."""
SKIPPED_FIELD = "skipped_updates"
"""The key under every test set of results.json that holds the share of the run's updates skipped."""


class SkippedUpdatesError(FloatingPointError):
    """More than `MAX_SKIPPED_SHARE` of a run's updates were skipped for non-finite values: its
    weights are barely trained, so they are not scored (no results.json, no model.safetensors)."""


def state_digest(state: Any) -> str:
    """SHA-256 over a checkpoint's contents (tensors by dtype, shape and bytes; the rest by repr)."""
    digest = hashlib.sha256()

    def walk(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            tensor = value.detach().cpu().contiguous()
            digest.update(f"T{tensor.dtype}{tuple(tensor.shape)}".encode())
            if tensor.numel():
                digest.update(tensor.reshape(-1).view(torch.uint8).numpy())
        elif isinstance(value, dict):
            digest.update(b"{")
            for key in sorted(value, key=repr):
                digest.update(repr(key).encode())
                walk(value[key])
            digest.update(b"}")
        elif isinstance(value, (list, tuple)):
            digest.update(b"[")
            for item in value:
                walk(item)
            digest.update(b"]")
        else:
            digest.update(repr(value).encode())

    walk(state)
    return digest.hexdigest()


def _first_line(error: BaseException) -> str:
    lines = str(error).splitlines()
    return (lines[0] if lines else type(error).__name__)[:120]


def _append_rows(path: Path, rows: list[dict]) -> None:
    """Append JSON rows (strict JSON: a non-finite value as null) and fsync them."""
    if rows:
        with open(path, "a") as f:
            f.writelines(_row_line(r) for r in rows)
            f.flush()
            os.fsync(f.fileno())


def _row_line(row: Any) -> str:
    """A row of a .jsonl file as written (strict JSON: a non-finite value as null)."""
    return json.dumps(finite_or_null(row), allow_nan=False) + "\n"


def _step_gap(rows: list[Any]) -> str | None:
    """Where a stage's update rows (``eval`` rows aside) skip a step: a stage counts from 0 by
    one step size (its first row's step), so a deleted row leaves a gap; None where none does."""
    stage, size, last = None, 0, 0
    for number, row in enumerate(rows, 1):
        if not isinstance(row, dict) or row.get("stage") == "eval" or not isinstance(row.get("step"), int):
            continue
        if row.get("stage") != stage:
            stage, size, last = row.get("stage"), row["step"], 0
        if row["step"] != last + size:
            return (f"line {number} (stage {stage}) is step {row['step']} after step {last}, where the stage "
                    f"counts by {size}: a row is missing or doubled")
        last = row["step"]
    return None


def _read_rows(path: Path) -> list[tuple[str, Any]]:
    """The JSON rows of an appended .jsonl file, each with where it is (``path line N``). A torn
    last row (a kill mid-append: no newline, and it does not parse) is left out; any other row
    that does not parse is refused, naming the file and the line. None for a missing file."""
    if not path.is_file():
        return []
    text = path.read_text()
    lines = text.splitlines()
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path} line {number}"
        try:
            rows.append((where, json.loads(line, parse_constant=_refuse_constant(where))))
        except json.JSONDecodeError as error:
            if number == len(lines) and not text.endswith("\n"):
                break  # torn by a kill: the checkpoint's row count never included it
            raise DamagedFileError(f"{where} is not a JSON row ({error.msg}); the file is damaged") from error
    return rows


def _refuse_constant(where: str) -> Any:
    """``json.loads``'s ``parse_constant``: the writers write strict JSON, never NaN or Infinity."""

    def refuse(constant: str) -> None:
        raise DamagedFileError(f"{where} holds {constant}, which its writer never writes: it was edited or damaged")

    return refuse


def _kind_error(value: Any, kind: str) -> str | None:
    """Why ``value`` is not of ``kind`` (``str``, ``int``, ``bool``, ``number``: finite or null;
    a trailing ``?``: or null), or None."""
    if kind.endswith("?"):
        if value is None:
            return None
        kind = kind[:-1]
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == "str" and not isinstance(value, str):
        return "not a string"
    if kind == "bool" and not isinstance(value, bool):
        return "not true or false"
    if kind == "int" and not (number and isinstance(value, int)):
        return "not an integer"
    if kind == "number" and value is not None:
        if not number:
            return "not a number"
        if not math.isfinite(value):
            return "not a finite number"
    return None


def check_fields(row: Any, where: str, fields: dict[str, str], *, required: tuple[str, ...] = (),
                 finite: bool = True) -> dict:
    """``row`` as its writer writes it: a JSON object holding ``required``, each of ``fields`` of its
    kind (see `_kind_error`), and (``finite``) no other number that is not finite; else
    DamagedFileError naming ``where`` and the field."""
    if not isinstance(row, dict):
        raise DamagedFileError(f"{where} is not an object: it was edited or damaged")
    for key in required:
        if key not in row:
            raise DamagedFileError(f"{where} has no {key!r}: it was edited or damaged")
    for key, value in row.items():
        problem = _kind_error(value, fields[key]) if key in fields else None
        if problem is None and finite and key not in fields:
            values = value if isinstance(value, list) else [value]
            if any(isinstance(v, float) and not math.isfinite(v) for v in values):
                problem = "not a finite number"
        if problem is not None:
            raise DamagedFileError(f"{where}: {key} is {value!r}, {problem}: it was edited or damaged")
    return row


# What the trainer writes in each metrics.jsonl row (an update's row has its loss too: null where
# it was not finite) and what runtime.machine_info and the trainer write in each machine.jsonl row.
METRICS_FIELDS = {"stage": "str", "epoch": "int", "step": "int", "loss": "number", "lr": "number",
                  "skipped": "bool"}
MACHINE_FIELDS = {"resumed": "bool", "time": "str", "host": "str", "cpu": "str?", "cores": "int?", "threads": "int",
                  "device": "str", "gpu": "str?", "platform": "str", "python": "str", "torch": "str",
                  "reptile_opt": "str"}


class RunFolder:
    """A run's folder and its files: config.yaml, metrics.jsonl, checkpoint.pt, model.safetensors,
    results.json and machine.jsonl. Every write is atomic and every read verified (see the module).

    Raises:
        ConfigError: `path` is empty.
    """
    def __init__(self, path: str | os.PathLike) -> None:
        if not os.fspath(path).strip():  # Path("") is the current directory
            raise ConfigError(f"Invalid run folder: {os.fspath(path)!r} (name a folder, e.g. --out runs/my-run)")
        self.path = Path(path)
        self.config = self.path / "config.yaml"
        self.metrics = self.path / "metrics.jsonl"
        self.checkpoint = self.path / "checkpoint.pt"
        self.results = self.path / "results.json"
        self.weights = self.path / "model.safetensors"
        self.machine = self.path / "machine.jsonl"
        self._metric_rows: int | None = None  # metrics.jsonl's rows, once counted (append_metrics)
        self._metric_hash: Any = None  # and the running digest of those rows (metrics_digest)

    @property
    def finished(self) -> bool:
        """Whether the final files are there (`verify_finished` checks them)."""
        return self.results.is_file() and self.weights.is_file()

    @property
    def started(self) -> bool:
        """Whether a run has trained here: a folder with only a config.yaml (a start that failed,
        or a run killed before its first checkpoint) holds nothing to resume and is free."""
        return self.checkpoint.is_file() or self.weights.is_file()

    # ---- the config ---------------------------------------------------------------------------
    def saved_config(self) -> RecipeConfig | None:
        return load_config(self.config) if self.config.is_file() else None

    def holds(self, config: RecipeConfig) -> bool:
        """Whether the folder is free (no run trained there) or holds a run of exactly ``config``."""
        saved = self.saved_config() if self.started else None
        return saved is None or config_to_yaml(saved) == config_to_yaml(config)

    def check(self, config: RecipeConfig) -> None:
        """Refuse a folder that holds another run (another recipe, or another config)."""
        if self.holds(config):
            return
        self._refuse(self.saved_config(), config, self.config)

    def _refuse(self, saved: RecipeConfig, config: RecipeConfig, where: Path) -> None:
        if saved.recipe != config.recipe:
            raise RunFolderError(f"{self.path} holds a run of recipe {saved.recipe!r} ({where.name}), not "
                                 f"{config.recipe!r}; choose another --out")
        changes = config_changes(saved, config)
        raise RunFolderError(f"{self.path} holds a run of {saved.recipe} with another config ({where.name}; "
                             f"{'; '.join(changes[:4])}{' …' if len(changes) > 4 else ''}); rerun with the "
                             "same overrides or choose another --out")

    def check_saved(self, text: str | None, config: RecipeConfig, where: Path) -> None:
        """Refuse a checkpoint or weights file whose stored config is not ``config``; one with no
        stored config (older files) only beside a config.yaml that `check` accepted."""
        if text is None:
            if not self.config.is_file():
                raise RunFolderError(f"{where} holds no config and {self.config} is missing: it cannot be told "
                                     "which run it is; restore config.yaml or choose another --out")
            return
        saved = config_from_yaml(text, str(where))
        if config_to_yaml(saved) != config_to_yaml(config):
            self._refuse(saved, config, where)

    def write_config(self, config: RecipeConfig) -> None:
        """Write config.yaml unless it holds ``config`` already (a failed start's is replaced)."""
        text = config_to_yaml(config)
        if not self.config.is_file() or self.config.read_text() != text:
            atomic_write_text(self.config, text)

    # ---- the lock -----------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator[bool]:
        """Hold the folder's lock (``.run.lock``, flock) or refuse at once: one writer per folder.
        Yields whether this call created the folder: of two processes that start on one fresh
        folder, the one refused the lock owns nothing there, whichever of them made the folder."""
        try:
            self.path.mkdir(parents=True)  # a path under a file: NotADirectoryError, naming it
            created = True
        except FileExistsError:
            if not self.path.is_dir():
                raise  # --out names a file: "File exists", naming it
            created = False
        with open(self.path / LOCK_NAME, "a+") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.seek(0)
                holder = handle.read().strip() or "another process"
                raise RunFolderError(f"{self.path} is in use by another run ({holder}, lock {LOCK_NAME}); wait for "
                                     "it to end or choose another --out") from None
            handle.seek(0)
            handle.truncate()
            handle.write(f"pid {os.getpid()}\n")
            handle.flush()
            try:
                remove_stale_temporaries(self.path, WRITTEN)  # nobody else writes here now
                yield created
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    # ---- metrics.jsonl ------------------------------------------------------------------------
    def read_metrics(self, *, validate: bool = True) -> list[dict]:
        """The rows; a torn last row (a kill mid-append) is dropped, a bad row elsewhere refused:
        one that does not parse, or (``validate``) is not as the trainer writes it (``stage``,
        ``epoch``, ``step``, an update's ``loss``; numbers finite or null), naming the line and field."""
        rows = _read_rows(self.metrics)
        self._count_rows([row for _, row in rows])
        if validate:  # after every row parsed: a row that is not JSON is named first
            for where, row in rows:
                check_fields(row, where, METRICS_FIELDS, required=("stage", "epoch", "step") + (
                    ("loss",) if isinstance(row, dict) and row.get("stage") != "eval" else ()))
        return [row for _, row in rows]

    def append_metrics(self, rows: list[dict]) -> int:
        """Append ``rows`` durably; the rows in the file (counted once, then kept up to date, so
        a run's checkpoints do not read the whole file each time)."""
        if self._metric_rows is None:
            self.read_metrics(validate=False)
        _append_rows(self.metrics, rows)
        for row in rows:
            self._metric_hash.update(_row_line(row).encode())
        self._metric_rows = (self._metric_rows or 0) + len(rows)
        return self._metric_rows

    def _count_rows(self, rows: list[Any]) -> None:
        self._metric_rows = len(rows)
        self._metric_hash = hashlib.sha256()
        for row in rows:
            self._metric_hash.update(_row_line(row).encode())

    def metrics_digest(self) -> str:
        """SHA-256 of the rows in metrics.jsonl (as written): a checkpoint stores it, and a resume
        checks that the rows it keeps are those the checkpoint was written after."""
        if self._metric_hash is None:
            self.read_metrics(validate=False)
        return str(self._metric_hash.hexdigest())

    def verify_metrics(self, lines: int, digest: str | None = None) -> list[dict]:
        """The first ``lines`` rows, refused where they are not the rows a checkpoint was written
        after: fewer of them, a gap in a stage's steps (a row deleted or doubled), or (``digest``:
        the checkpoint's `metrics_digest`) any other change."""
        rows = self.read_metrics()
        if len(rows) < lines:
            raise RunFolderError(f"{self.metrics} holds {len(rows)} rows, but {self.checkpoint.name} was written "
                                 f"after {lines}: rows were lost (the file was shortened or deleted); restore it, "
                                 "or delete the folder to train again")
        kept = rows[:lines]
        gap = _step_gap(kept)
        if gap is None and digest is not None:
            self._count_rows(kept)
            if self.metrics_digest() != digest:
                gap = "they differ from those it was written after (edited, reordered or replaced)"
        if gap is not None:
            raise RunFolderError(f"{self.metrics}'s first {lines} rows are not the ones {self.checkpoint.name} was "
                                 f"written after: {gap}; restore the file, or delete the folder to train again")
        return kept

    def truncate_metrics(self, lines: int, digest: str | None = None) -> None:
        """Keep the first ``lines`` rows (`verify_metrics` checks them): a killed run's rows after
        its last checkpoint are logged again."""
        kept = self.verify_metrics(lines, digest)
        atomic_write_text(self.metrics, "".join(_row_line(r) for r in kept))
        self._count_rows(kept)

    # ---- machine.jsonl ------------------------------------------------------------------------
    def record_machine(self, row: dict) -> None:
        """Append the row of a process that trains this folder (``runtime.machine_info``)."""
        text = self.machine.read_text() if self.machine.is_file() else ""
        if not text.endswith("\n") and text:  # torn by a kill mid-append: drop the fragment first
            atomic_write_text(self.machine, text[:text.rfind("\n") + 1])
        _append_rows(self.machine, [row])

    def read_machines(self) -> list[dict]:
        """The rows of machine.jsonl, oldest first (none for a folder trained before it existed);
        a torn last row is left out, any other bad row refused, naming the file."""
        # a torn last row is dropped from the file by the next record_machine
        rows = _read_rows(self.machine)
        return [check_fields(row, where, MACHINE_FIELDS, required=("resumed",)) for where, row in rows]

    # ---- checkpoint, weights, results ---------------------------------------------------------
    def load_checkpoint(self) -> dict[str, Any] | None:
        """The checkpoint, verified against its digest; a damaged one refused, naming the file."""
        if not self.checkpoint.is_file():
            return None
        try:
            state = torch.load(self.checkpoint, map_location="cpu", weights_only=True)
        except Exception as error:  # empty, truncated, garbage: torch's messages name no file
            raise DamagedFileError(f"{self.checkpoint} cannot be read ({_first_line(error)}): it is "
                                 "damaged; delete it to train the run again") from error
        if not isinstance(state, dict) or not {"model", "progress", "metrics_lines"} <= state.keys():
            raise DamagedFileError(f"{self.checkpoint} is not a checkpoint of a run; delete it or choose another --out")
        digest = state.pop("digest", None)
        if digest is not None and digest != state_digest(state):
            raise DamagedFileError(f"{self.checkpoint} is damaged (its contents do not match its digest); delete it "
                                 "to train the run again")
        return state

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        state = {**state, "digest": state_digest(state)}
        buffer = io.BytesIO()  # serialised first: a full disk is then an OSError of the write
        torch.save(state, buffer)
        atomic_write_bytes(self.checkpoint, buffer.getbuffer())

    def write_weights(self, model: nn.Module, config: RecipeConfig | None = None) -> None:
        weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        run = {"digest": state_digest(weights), "config": config_to_yaml(config) if config is not None else None}
        # One metadata key: safetensors orders several as a hash map does, so the bytes would vary.
        atomic_write_bytes(self.weights, save_safetensors(weights, {"run": json.dumps(run, sort_keys=True)}))

    def verify_weights(self, config: RecipeConfig) -> None:
        """Refuse a damaged model.safetensors, or one of another config (its metadata)."""
        try:
            with safe_open(str(self.weights), "pt") as f:
                metadata = json.loads((f.metadata() or {}).get("run", "{}"))
            weights = load_file(str(self.weights))
        except Exception as error:
            raise DamagedFileError(f"{self.weights} cannot be read ({_first_line(error)}): it is "
                                 "damaged") from error
        if "digest" in metadata and metadata["digest"] != state_digest(weights):
            raise DamagedFileError(f"{self.weights} is damaged (its tensors do not match its digest)")
        self.check_saved(metadata.get("config"), config, self.weights)

    def stored_config(self, source: Path) -> str | None:
        """The config (YAML) stored in ``source``: the weights' metadata or the checkpoint's ``config``."""
        if source == self.weights:
            try:
                with safe_open(str(source), "pt") as f:
                    return json.loads((f.metadata() or {}).get("run", "{}")).get("config")
            except Exception as error:
                raise DamagedFileError(f"{source} cannot be read ({_first_line(error)}): it is damaged") from error
        state = self.load_checkpoint() if source == self.checkpoint else None
        return None if state is None else state.get("config")

    def restore_config(self) -> Path | None:
        """Put back a deleted config.yaml from the config stored with the run (the weights' metadata,
        else the checkpoint's), atomically and saying so (a warning: stderr in the CLI); the file it
        came from, None where config.yaml is there, RunFolderError saying how where none stores it."""
        if self.config.is_file():
            return None
        for source in (self.weights, self.checkpoint):
            text = self.stored_config(source) if source.is_file() else None
            if text is not None:
                config_from_yaml(text, str(source))  # a config that parses, or an error naming the file
                try:
                    atomic_write_text(self.config, text)
                except OSError as error:  # a read-only folder: name config.yaml, not the temporary file
                    raise RunFolderError(f"{self.config} is missing and cannot be put back from {source.name} "
                                         f"({error.strerror or error}): make {self.path} writable, or copy the "
                                         "folder somewhere writable") from error
                logger.warning("restored %s from %s (the config stored with the run)", self.config, source.name)
                return source
        raise RunFolderError(f"{self.config} is missing and neither {self.weights.name} nor {self.checkpoint.name} "
                             f"stores the run's config: restore config.yaml (`depth-recipes show RECIPE` with the "
                             "run's overrides prints it) or train the run again in another folder")

    def skipped_share(self) -> tuple[int, int]:
        """(skipped, attempted): the update rows of metrics.jsonl (``eval`` rows aside) and how
        many of them were skipped (``"skipped": true``)."""
        rows = [r for r in self.read_metrics() if r.get("stage") != "eval"]
        return sum(bool(r.get("skipped")) for r in rows), len(rows)

    def write_results(self, results: dict[str, dict[str, float]]) -> None:
        atomic_write_text(self.results, json.dumps(finite_or_null(results), indent=2, allow_nan=False))

    def read_results(self) -> dict[str, dict[str, float]]:
        """results.json as ``write_results`` writes it: test set → metric → a finite number (or a
        string such as the protocol's name), else DamagedFileError naming the file and the field (a
        null too: a run's metrics are finite, so a null was edited in)."""

        def refuse(constant: str) -> None:  # write_results never writes NaN or Infinity
            raise DamagedFileError(f"{self.results} holds {constant}, which write_results never writes: it was "
                                   "edited or damaged")

        try:
            results = json.loads(self.results.read_text(), parse_constant=refuse)
        except (OSError, json.JSONDecodeError) as error:
            raise DamagedFileError(f"{self.results} cannot be read ({error}): it is damaged") from error
        if not isinstance(results, dict):
            raise DamagedFileError(f"{self.results} does not hold a mapping of test sets to metrics")
        for test, metrics in results.items():
            if not isinstance(metrics, dict):
                raise DamagedFileError(f"{self.results}: {test} does not hold a mapping of metrics")
            for name, value in metrics.items():
                number = isinstance(value, (int, float)) and not isinstance(value, bool)
                if value is None:
                    raise DamagedFileError(f"{self.results}: {test}.{name} is null, which a run never writes (its "
                                           "metrics are finite): it was edited or damaged")
                if not (isinstance(value, str) or (number and math.isfinite(value))):
                    raise DamagedFileError(f"{self.results}: {test}.{name} is {value!r}, not a finite number")
        return results

    def verify_finished(self, config: RecipeConfig) -> None:
        """A finished folder's weights and results checked before they are returned as ``config``'s."""
        self.verify_weights(config)
        self.read_results()
        self.restore_config()  # a deleted config.yaml: the weights' (just checked to be ``config``)


def load_weights(model: nn.Module, path: str | os.PathLike) -> nn.Module:
    """Load ``model.safetensors``, a ``checkpoint.pt`` (its ``"model"``) or a saved state_dict;
    a run's file whose contents do not match its stored digest is refused (`WeightsFileError`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Weights file not found: {path}")
    try:
        if path.suffix == ".safetensors":
            with safe_open(str(path), "pt") as f:
                digest = json.loads((f.metadata() or {}).get("run", "{}")).get("digest")
            state = load_file(str(path))
            stored = state
        else:
            stored = torch.load(path, map_location="cpu", weights_only=True)
            digest = stored.pop("digest", None) if isinstance(stored, dict) else None
            state = stored.get("model", stored) if isinstance(stored, dict) else stored
    except Exception as error:  # truncated or foreign
        raise WeightsFileError(f"Could not load weights from {path}: {str(error).splitlines()[0]}") from error
    # A run's files carry a digest (of the tensors, of the whole checkpoint): damaged ones are refused.
    if isinstance(digest, str) and digest != state_digest(stored):
        raise WeightsFileError(f"{path} is damaged: its contents do not match the digest stored with them "
                               "(the file was edited or corrupted); restore it or train the run again")
    try:
        model.load_state_dict(state)
    except Exception as error:  # another encoder's weights: the model's keys and shapes differ
        encoder = getattr(model, "encoder_name", None)
        hint = (f"; built for model.encoder={encoder}, it may be another encoder's weights: pass "
                "model.encoder=NAME (the one it was trained with)") if encoder else \
            "; pass the model.factory and model.factory_args (or model.encoder) it was trained with"
        first = str(error).splitlines()
        detail = next((line.strip() for line in first[1:] if line.strip()), first[0] if first else "")
        raise WeightsFileError(f"Could not load weights from {path} ({detail[:160]}){hint}") from error
    return model


def stored_run_config(path: str | os.PathLike) -> RecipeConfig | None:
    """The resolved config a run stored with weights file ``path`` (model.safetensors' metadata,
    a checkpoint.pt's ``config``), for `eval` and `export-pointcloud` of the file to score it as
    its folder would be scored (the run's ``data.train`` decides the protocol, its
    ``data.options`` the test images); None where the file stores none (a plain state_dict) or
    cannot be read (`load_weights` then says so, naming it)."""
    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            with safe_open(str(path), "pt") as f:
                text = json.loads((f.metadata() or {}).get("run", "{}")).get("config")
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
            text = state.get("config") if isinstance(state, dict) else None
    except Exception:  # unreadable: load_weights says so, naming the file
        return None
    return config_from_yaml(text, str(path)) if isinstance(text, str) else None


def assumed_config_note(path: str | os.PathLike, stored: RecipeConfig | None, config: RecipeConfig,
                        test: str) -> str:
    """The line `eval` of a weights file prints: where its config came from (the run's, stored
    with the weights, or the defaults), the training set that decides ``test``'s protocol, and
    how many test images the options and ``data.test_limit`` give."""
    protocol = "intra-dataset" if test == config.data.train else "zero-shot"
    limit = f", data.test_limit={config.data.test_limit}" if config.data.test_limit is not None else ""
    options = f", data.options.{test}={dict(config.data.options[test])}" if test in config.data.options else ""
    if stored is None:
        return (f"{path} stores no run config: the defaults are assumed where no key=value is given "
                f"(data.train={config.data.train}: {test} is scored {protocol}{options}{limit}); pass the run's "
                "model.* and data.* keys if they differ")
    return (f"{path}: the config of its {stored.recipe} run is reused (data.train={config.data.train}: {test} is "
            f"scored {protocol}{options}{limit}); key=value changes a key")


def run_weights(run: str | os.PathLike) -> Path:
    """The weights of a run folder: the final ``model.safetensors``, else the latest checkpoint."""
    folder = RunFolder(run)
    for path in (folder.weights, folder.checkpoint):
        if path.is_file():
            return path
    raise FileNotFoundError(f"{folder.path} holds neither model.safetensors nor checkpoint.pt")
