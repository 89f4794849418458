"""Tests for z3d.eval.metrics.depth against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from z3d.eval.metrics import METRIC_INFO
from z3d.eval.metrics.alignment import AlignmentConfig
from z3d.eval.metrics.depth import (
    ABS_REL,
    DELTA1,
    DELTA2,
    DELTA3,
    DEPTH_METRICS,
    RMSE,
    abs_rel,
    delta_accuracy,
    depth_metrics,
    evaluate_depth,
    rmse,
)
from z3d.eval.metrics.names import ALIGN_SCALE, ALIGN_SHIFT, NUM_VALID

NAN, INF = float("nan"), float("inf")

# pred a and GT d on four valid pixels:
#   a = [1, 2, 3, 7.6], d = [1, 1, 4, 4]
#   |a-d|/d = [0, 1, 0.25, 0.9]                  -> AbsRel = 2.15 / 4 = 0.5375
#   max(a/d, d/a) = [1, 2, 4/3, 1.9]             -> δ<1.25: 1/4; δ<1.5625: 2/4; δ<1.953125: 3/4
#   (a-d)² = [0, 1, 1, 12.96]                    -> RMSE = sqrt(14.96 / 4) = sqrt(3.74)
PRED = [[1.0, 2.0], [3.0, 7.6]]
GT = [[1.0, 1.0], [4.0, 4.0]]


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def test_smoke():
    out = depth_metrics(torch.rand(5, 5) + 1, torch.rand(5, 5) + 1)
    assert set(out) == {*DEPTH_METRICS, NUM_VALID}


def test_numerics_hand_computed():
    pred, gt = _t(PRED), _t(GT)
    assert float(abs_rel(pred, gt)) == pytest.approx(0.5375)
    assert float(delta_accuracy(pred, gt)) == pytest.approx(0.25)
    assert float(delta_accuracy(pred, gt, threshold=1.25**2)) == pytest.approx(0.5)
    assert float(delta_accuracy(pred, gt, threshold=1.25**3)) == pytest.approx(0.75)
    assert float(rmse(pred, gt)) == pytest.approx(math.sqrt(3.74))
    out = depth_metrics(pred, gt)
    assert float(out[ABS_REL]) == pytest.approx(0.5375)
    assert float(out[DELTA1]) == pytest.approx(0.25)
    assert float(out[DELTA2]) == pytest.approx(0.5)
    assert float(out[DELTA3]) == pytest.approx(0.75)
    assert float(out[RMSE]) == pytest.approx(math.sqrt(3.74))
    assert float(out[NUM_VALID]) == 4


def test_invalid_gt_and_mask_excluded():
    # Same four pixels plus GT 0 / NaN / inf / negative pixels and one masked-out pixel, all
    # with wild predictions: the metrics must not change.
    pred = _t([[1.0, 2.0, 100.0, 100.0], [3.0, 7.6, 100.0, 100.0], [50.0, 0.0, 0.0, 0.0]])
    gt = _t([[1.0, 1.0, 0.0, NAN], [4.0, 4.0, INF, -2.0], [1.0, 0.0, 0.0, 0.0]])
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[2, 0] = False
    out = depth_metrics(pred, gt, mask)
    assert float(out[ABS_REL]) == pytest.approx(0.5375)
    assert float(out[DELTA3]) == pytest.approx(0.75)
    assert float(out[RMSE]) == pytest.approx(math.sqrt(3.74))
    assert float(out[NUM_VALID]) == 4


def test_nonfinite_prediction_dropped_and_nonpositive_penalised():
    # pred NaN on a valid GT pixel: dropped. pred -1 vs d = 1: |a-d|/d = 2 and never a δ inlier.
    pred, gt = _t([[1.0, NAN, -1.0]]), _t([[1.0, 2.0, 1.0]])
    # AbsRel = (0 + 2)/2 = 1, δ1 = 1/2
    assert float(abs_rel(pred, gt)) == pytest.approx(1.0)
    assert float(delta_accuracy(pred, gt)) == pytest.approx(0.5)
    assert float(delta_accuracy(_t([[0.0]]), _t([[1.0]]))) == 0.0


def test_delta_threshold_is_strict():
    # ratio exactly 1.25 is not an inlier (max(a/d, d/a) < 1.25)
    assert float(delta_accuracy(_t([[1.25]]), _t([[1.0]]))) == 0.0


@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.parametrize("S", [1, 3])
def test_shapes(B, S):
    pred = torch.rand(B, S, 4, 5) + 0.5
    gt = torch.rand(B, S, 4, 5) + 0.5
    out = depth_metrics(pred, gt)
    for name in (*DEPTH_METRICS, NUM_VALID):
        assert out[name].shape == (B, S) and out[name].dtype == torch.float64
    # per image: the same as computing one image alone
    assert float(out[ABS_REL][-1, -1]) == pytest.approx(float(abs_rel(pred[-1, -1], gt[-1, -1])))


def test_evaluate_depth_aligns_first():
    gt = torch.rand(2, 6, 6, dtype=torch.float64) + 1.0
    pred = (gt - 1.0) / 2.0  # gt = 2 pred + 1 exactly
    out = evaluate_depth(pred, gt)
    torch.testing.assert_close(out[ABS_REL], torch.zeros(2, dtype=torch.float64), atol=1e-9, rtol=0)
    assert torch.equal(out[DELTA1], torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(out[ALIGN_SCALE], torch.full((2,), 2.0, dtype=torch.float64))
    torch.testing.assert_close(out[ALIGN_SHIFT], torch.full((2,), 1.0, dtype=torch.float64))
    # without alignment the same prediction is bad
    assert bool((depth_metrics(pred, gt)[ABS_REL] > 0.4).all())


def test_evaluate_depth_constant_gt_is_nan_free():
    # pred [1, 2, 4], gt constant 3: lstsq falls back to scale-only s = 1 (see alignment tests):
    # a = [1, 2, 4], |a-3|/3 = [2/3, 1/3, 1/3] -> AbsRel 4/9.
    out = evaluate_depth(_t([[1.0, 2.0, 4.0]]), _t([[3.0, 3.0, 3.0]]), config=AlignmentConfig(mode="lstsq"))
    assert float(out[ABS_REL]) == pytest.approx(4 / 9)
    assert all(math.isfinite(float(v)) for v in out.values())


def test_numpy_input():
    out = depth_metrics(np.array(PRED, dtype=np.float32), np.array(GT))
    assert float(out[ABS_REL]) == pytest.approx(0.5375, rel=1e-6)


def test_raises():
    with pytest.raises(ValueError, match="mask: no valid pixels"):
        abs_rel(torch.ones(2, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="mask: no valid pixels"):
        depth_metrics(torch.ones(2, 2), torch.full((2, 2), NAN))
    with pytest.raises(ValueError, match="gt"):
        rmse(torch.ones(2, 2), torch.ones(3, 2))
    with pytest.raises(ValueError, match="mask"):
        delta_accuracy(torch.ones(2, 2), torch.ones(2, 2), torch.ones(2, 3, dtype=torch.bool))


def test_metric_names_are_registered():
    assert len(set(DEPTH_METRICS)) == len(DEPTH_METRICS)
    for name in (*DEPTH_METRICS, NUM_VALID, ALIGN_SCALE, ALIGN_SHIFT):
        assert name in METRIC_INFO
    assert METRIC_INFO[ABS_REL].higher_is_better is False
    assert METRIC_INFO[DELTA1].higher_is_better is True


def test_deterministic():
    g = torch.Generator().manual_seed(0)
    pred, gt = torch.rand(3, 9, 9, generator=g) + 0.1, torch.rand(3, 9, 9, generator=g) + 0.1
    a, b = evaluate_depth(pred, gt), evaluate_depth(pred, gt)
    assert all(torch.equal(a[k], b[k]) for k in a)
