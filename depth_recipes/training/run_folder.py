"""The run folder: its files, the config check, checkpoints, weights and results.

* ``config.yaml``: the resolved config, recipe name included;
* ``metrics.jsonl``: a row per optimizer update (``stage``, ``epoch``, ``step``, ``loss``, …),
  appended at every checkpoint;
* ``checkpoint.pt``: the model, the stage's optimizer / scheduler / augmentation RNG states
  (``None`` at a stage boundary), the RNG states and the position in the data;
* ``model.safetensors`` and ``results.json`` when the run is finished.

Every file is written atomically (``depth_recipes.files``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from ..files import atomic_write, atomic_write_text
from ..recipes.config import ConfigError, RecipeConfig, config_to_yaml, load_config

__all__ = ["RunFolder", "WeightsFileError", "load_weights", "run_weights"]


class WeightsFileError(ValueError):
    """A weights file that cannot be loaded into the model (truncated, foreign, another encoder's)."""


class RunFolder:
    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.config = self.path / "config.yaml"
        self.metrics = self.path / "metrics.jsonl"
        self.checkpoint = self.path / "checkpoint.pt"
        self.results = self.path / "results.json"
        self.weights = self.path / "model.safetensors"

    @property
    def finished(self) -> bool:
        return self.results.is_file() and self.weights.is_file()

    # ---- the config ---------------------------------------------------------------------------
    def holds(self, config: RecipeConfig) -> bool:
        """Whether the folder is empty of runs or holds a run of exactly ``config``."""
        return not self.config.is_file() or config_to_yaml(load_config(self.config)) == config_to_yaml(config)

    def check(self, config: RecipeConfig) -> None:
        """Refuse a folder that holds another run (another recipe, or another config)."""
        if self.holds(config):
            return
        saved = load_config(self.config)
        if saved.recipe != config.recipe:
            raise ConfigError(f"{self.path} holds a run of recipe {saved.recipe!r}, not "
                              f"{config.recipe!r}; choose another --out")
        raise ConfigError(f"{self.path} holds a run of {saved.recipe} with another config; "
                          "rerun with the same overrides or choose another --out")

    def write_config(self, config: RecipeConfig) -> None:
        if not self.config.is_file():
            atomic_write_text(self.config, config_to_yaml(config))

    # ---- metrics.jsonl ------------------------------------------------------------------------
    def read_metrics(self) -> list[dict]:
        if not self.metrics.is_file():
            return []
        return [json.loads(line) for line in self.metrics.read_text().splitlines() if line.strip()]

    def append_metrics(self, rows: list[dict]) -> int:
        """Append ``rows`` durably; the rows in the file."""
        if rows:
            with open(self.metrics, "a") as f:
                f.writelines(json.dumps(r) + "\n" for r in rows)
                f.flush()
                os.fsync(f.fileno())
        return len(self.read_metrics())

    def truncate_metrics(self, lines: int) -> None:
        """Keep the first ``lines`` rows: a killed run's rows after its last checkpoint are logged again."""
        rows = self.read_metrics()[:lines]
        atomic_write_text(self.metrics, "".join(json.dumps(r) + "\n" for r in rows))

    # ---- checkpoint, weights, results ---------------------------------------------------------
    def load_checkpoint(self) -> dict[str, Any] | None:
        if not self.checkpoint.is_file():
            return None
        return torch.load(self.checkpoint, map_location="cpu", weights_only=True)

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        atomic_write(self.checkpoint, lambda p: torch.save(state, p))

    def write_weights(self, model: nn.Module) -> None:
        weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        atomic_write(self.weights, lambda p: save_file(weights, str(p)))

    def write_results(self, results: dict[str, dict[str, float]]) -> None:
        atomic_write_text(self.results, json.dumps(results, indent=2))

    def read_results(self) -> dict[str, dict[str, float]]:
        return json.loads(self.results.read_text())


def load_weights(model: nn.Module, path: str | os.PathLike) -> nn.Module:
    """Load ``model.safetensors``, a ``checkpoint.pt`` (its ``"model"``) or a saved state_dict."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Weights file not found: {path}")
    try:
        if path.suffix == ".safetensors":
            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
            state = state.get("model", state) if isinstance(state, dict) else state
        model.load_state_dict(state)
    except Exception as error:  # truncated, foreign, or another encoder's weights
        raise WeightsFileError(f"Could not load weights from {path}: {str(error).splitlines()[0]}") from None
    return model


def run_weights(run: str | os.PathLike) -> Path:
    """The weights of a run folder: the final ``model.safetensors``, else the latest checkpoint."""
    folder = RunFolder(run)
    for path in (folder.weights, folder.checkpoint):
        if path.is_file():
            return path
    raise FileNotFoundError(f"{folder.path} holds neither model.safetensors nor checkpoint.pt")
