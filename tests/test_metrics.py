"""The evaluation protocol's properties and hand-computed values."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from depth_recipes.metrics import METRIC_NAMES, DepthEvaluator, compute_depth_metrics


def depth_maps(seed, shape=(2, 1, 6, 8)):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g, dtype=torch.float64) * 8 + 0.5


@given(seed=st.integers(0, 10_000), median=st.booleans())
def test_perfect_predictions_give_zero_errors_and_unit_deltas(seed, median):
    gt = depth_maps(seed)
    m = compute_depth_metrics(gt.clone(), gt, median_scale=median)
    for k in ("mae", "abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert m[k] == pytest.approx(0.0, abs=1e-12)
    assert m["delta1"] == m["delta2"] == m["delta3"] == 1.0


@given(seed=st.integers(0, 10_000), scale=st.floats(0.05, 20.0))
def test_median_scaled_metrics_are_invariant_to_scaling_the_prediction(seed, scale):
    gt, pred = depth_maps(seed), depth_maps(seed + 1)
    a = compute_depth_metrics(pred, gt, median_scale=True, cap=100.0)
    b = compute_depth_metrics(pred * scale, gt, median_scale=True, cap=100.0)
    for k in METRIC_NAMES:
        assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12)


@given(seed=st.integers(0, 10_000))
def test_deltas_are_monotone_fractions(seed):
    m = compute_depth_metrics(depth_maps(seed), depth_maps(seed + 7))
    assert 0.0 <= m["delta1"] <= m["delta2"] <= m["delta3"] <= 1.0


@given(seed=st.integers(0, 10_000), bad=st.sampled_from([0.0, float("nan"), float("inf"), 11.0, -1.0]))
def test_invalid_ground_truth_never_counts(seed, bad):
    gt, pred = depth_maps(seed), depth_maps(seed + 3)
    reference = compute_depth_metrics(pred[:, :, :, :4], gt[:, :, :, :4])
    spoiled = gt.clone()
    spoiled[:, :, :, 4:] = bad  # beyond the cap, zero, NaN, inf or negative: all invalid
    assert compute_depth_metrics(pred, spoiled) == pytest.approx(
        compute_depth_metrics(pred, torch.where(torch.arange(8) < 4, gt, torch.nan)))
    cropped = compute_depth_metrics(pred, spoiled, crop=(0, 6, 0, 4))
    assert cropped == pytest.approx(reference)


def test_hand_computed_values():
    gt = torch.tensor([[2.0, 4.0]])
    pred = torch.tensor([[1.0, 5.0]])
    m = compute_depth_metrics(pred, gt)
    assert m["mae"] == pytest.approx(1.0)
    assert m["abs_rel"] == pytest.approx((0.5 + 0.25) / 2)
    assert m["sq_rel"] == pytest.approx((1 / 2 + 1 / 4) / 2)
    assert m["rmse"] == pytest.approx(1.0)
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(0.5) ** 2 + math.log(1.25) ** 2) / 2))
    # ratios 2 and exactly 1.25: 1.25 is not < 1.25; 2 is above 1.25² and 1.25³
    assert (m["delta1"], m["delta2"], m["delta3"]) == (0.0, 0.5, 0.5)


def test_prediction_is_resized_to_the_ground_truth():
    gt = torch.full((1, 1, 8, 8), 3.0)
    m = compute_depth_metrics(torch.full((1, 1, 4, 4), 3.0), gt)
    assert m["rmse"] == pytest.approx(0.0)


def test_eigen_crop_and_evaluator_pooling_and_variance():
    gt = torch.full((1, 1, 480, 640), 2.0)
    gt[..., :45, :] = 100.0  # outside the Eigen crop, and beyond the cap anyway
    pred = gt.clone()
    pred[..., 45:471, 41:601] = 2.0
    pred[..., 460:, :] = 4.0  # partly inside the crop
    m = compute_depth_metrics(pred, gt, crop="eigen")
    assert m["mae"] == pytest.approx(2.0 * (471 - 460) / (471 - 45))

    ev = DepthEvaluator(pooling="image")
    px = DepthEvaluator(pooling="pixel")
    a, b = torch.full((1, 1, 2, 2), 1.0), torch.full((1, 1, 2, 2), 2.0)
    b_gt = b.clone()
    b_gt[..., 0, :] = 0  # half the pixels of the second image are invalid
    for e in (ev, px):
        e.update(a, a)
        e.update(b + 1, b_gt)
    assert ev.compute()["mae"] == pytest.approx(0.5)
    assert px.compute()["mae"] == pytest.approx(1.0 * 2 / 6)
    # absolute errors over all valid pixels: four 0s and two 1s -> variance 2/6 - (2/6)²
    assert ev.compute()["error_var"] == pytest.approx(2 / 6 - (2 / 6) ** 2)
    assert px.compute()["error_var"] == ev.compute()["error_var"]
    with pytest.raises(ValueError, match="no image with valid ground truth"):
        DepthEvaluator().compute()


@given(seed=st.integers(0, 10_000))
def test_error_variance_is_the_variance_of_absolute_errors_over_all_pixels(seed):
    gt, pred = depth_maps(seed), depth_maps(seed + 11)
    gt[0, 0, :2] = 0.0  # invalid pixels stay out
    ev = DepthEvaluator()
    ev.update(pred, gt)
    valid = gt > 1e-3
    errors = (pred - gt).abs()[valid]
    assert ev.compute()["error_var"] == pytest.approx(errors.var(unbiased=False).item(), rel=1e-9, abs=1e-12)
