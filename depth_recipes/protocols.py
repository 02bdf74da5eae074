"""The paper's two evaluation protocols (see docs/protocols.md), chosen per (train, test) pair.

* intra-dataset (test set of the training dataset): the dataset's cap (Hypersim 20 m, else
  10 m), no median scaling; NYUv2 at 480 × 640 also takes the Eigen crop;
* zero-shot cross-dataset (any other test set): per-image median scaling, 10 m cap.

Predictions are made at the training resolution (``data.size``) and resized bilinearly to the
ground truth's; metrics are averaged over images, as the paper's code base does. This is the
evaluation layer: it uses the training layer's data helpers, never the trainer (which takes
`evaluate_all` as an argument).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from .metrics import DepthEvaluator
from .recipes.config import RecipeConfig, dataset_cap
from .training.data import collate, create_test_dataset
from .training.runtime import bars_disabled

__all__ = ["Protocol", "protocol_for", "evaluate", "evaluate_all", "predict", "NonFinitePredictionError",
           "NonPositivePredictionError"]


class NonFinitePredictionError(FloatingPointError):
    """The model predicts NaN or infinite depth: its scores would be meaningless (clamped and
    median-scaled into a constant), so none are given."""


class NonPositivePredictionError(NonFinitePredictionError):
    """The model predicts depth ≤ 0, which no metric depth is: clamped to the smallest depth it
    would score as a constant (and median scaling divides by it), so none are given."""


@dataclass(frozen=True)
class Protocol:
    """An evaluation protocol (`protocol_for`): `name` is `"intra"` or `"cross"`; ground truth is scored in
    (`min_valid_depth`, `cap`] metres, predictions median-scaled if `median_scale`, and `crop` names an
    evaluation crop (`"eigen"` for NYUv2) or None.
    """
    name: str  # "intra" or "cross"
    cap: float
    median_scale: bool
    crop: str | None = None
    min_valid_depth: float = 0.01  # DistDepth's gt > 0.01; the Eigen protocol for NYUv2 counts (1e-3, 10]


def protocol_for(train: str, test: str) -> Protocol:
    """The protocol of a (`train`, `test`) dataset pair: `intra` (the dataset's cap, no median scaling;
    NYUv2 with the Eigen crop) when they are the same dataset, else `cross` (10 m cap, per-image median
    scaling).
    """
    if train == test:
        if test == "nyuv2":
            return Protocol("intra", 10.0, False, "eigen", min_valid_depth=1e-3)
        return Protocol("intra", dataset_cap(test), False)
    return Protocol("cross", 10.0, True)


@torch.no_grad()
def predict(model: nn.Module, image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Depth for images of any size: run at ``size``, resized back to the input's."""
    model.eval()
    x = image if tuple(image.shape[-2:]) == tuple(size) else F.interpolate(
        image, size=size, mode="bilinear", align_corners=False, antialias=True)
    depth = model(x)
    if depth.shape[-2:] != image.shape[-2:]:
        depth = F.interpolate(depth, size=image.shape[-2:], mode="bilinear", align_corners=False)
    return depth


def evaluate(model: nn.Module, dataset, protocol: Protocol, size: tuple[int, int], *, batch_size: int = 8,
             progress: bool | None = None, desc: str = "eval") -> dict[str, float]:
    """Score `model` on `dataset` under `protocol`, predicting at the training `size` (H, W).

    Returns:
        The metrics (`METRIC_NAMES`, averaged over images) by name.

    Raises:
        NonFinitePredictionError: the model predicts NaN or infinite depth
            (`NonPositivePredictionError`: depth ≤ 0).
    """
    device = next(model.parameters()).device
    evaluator = DepthEvaluator(cap=protocol.cap, median_scale=protocol.median_scale, crop=protocol.crop,
                               min_valid_depth=protocol.min_valid_depth)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate)
    for index, batch in enumerate(tqdm(loader, desc=desc, leave=False, disable=bars_disabled(progress))):
        pred = predict(model, batch["image"].to(device), size)
        if not bool(torch.isfinite(pred).all()):
            bad = int((~torch.isfinite(pred)).sum())
            raise NonFinitePredictionError(
                f"{desc}: the model predicts non-finite depth ({bad} of {pred.numel()} pixels in images "
                f"{index * batch_size}-{index * batch_size + len(pred) - 1}); its weights hold NaN or inf (a "
                "diverged run?), so it is not scored")
        if not bool((pred > 0).all()):
            bad = int((pred <= 0).sum())
            raise NonPositivePredictionError(
                f"{desc}: the model predicts depth ≤ 0 ({bad} of {pred.numel()} pixels in images "
                f"{index * batch_size}-{index * batch_size + len(pred) - 1}); depth is positive metres (an own "
                "model's output: docs/models.md), so it is not scored")
        evaluator.update(pred.cpu(), batch["depth"], valid=batch["valid"])
    return evaluator.compute()


def evaluate_all(model: nn.Module, config: RecipeConfig, *, progress: bool | None = None
                 ) -> dict[str, dict[str, float]]:
    """``{test dataset: metrics}`` over ``config.data.test``, each under its protocol."""
    results = {}
    for name in config.data.test:
        protocol = protocol_for(config.data.train, name)
        metrics = evaluate(model, create_test_dataset(config, name), protocol, tuple(config.data.size),
                           batch_size=config.train.batch_size, progress=progress, desc=f"eval {name}")
        results[name] = {**metrics, "protocol": protocol.name}
    return results
