"""Tests for z3d.eval.metrics.gradients against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from z3d.eval.metrics import METRIC_INFO
from z3d.eval.metrics.gradients import (
    compare_depth_gradients,
    depth_gradient_magnitude,
    gradient_distance,
    gradient_stats,
)
from z3d.eval.metrics.names import (
    GRAD_MEAN,
    GRAD_MEAN_DIFF,
    GRAD_P50,
    GRAD_P90,
    GRAD_P99,
    GRAD_SPIKE_EXCESS,
    GRAD_WASSERSTEIN,
)

# Every row is [1, 2, 4]: g_x = 1 at column 0, 2 at column 1; g_y = 0. Gradients exist at the
# 2x2 top-left pixels (last row / column have no forward neighbour): magnitudes [1, 2; 1, 2].
RAMP = [[1.0, 2.0, 4.0]] * 3


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def test_smoke():
    mag, valid = depth_gradient_magnitude(torch.rand(5, 6) + 1)
    assert mag.shape == valid.shape == (5, 6)


def test_magnitude_hand_computed():
    mag, valid = depth_gradient_magnitude(_t(RAMP))
    torch.testing.assert_close(mag, _t([[1, 2, 0], [1, 2, 0], [0, 0, 0]]))
    assert valid.tolist() == [[True, True, False], [True, True, False], [False, False, False]]
    # transposed image: the same magnitudes from g_y
    mag_t, _ = depth_gradient_magnitude(_t(RAMP).T)
    torch.testing.assert_close(mag_t, _t([[1, 1, 0], [2, 2, 0], [0, 0, 0]]))
    # d = i + j: g_x = g_y = 1 -> sqrt(2)
    i, j = torch.meshgrid(torch.arange(3.0), torch.arange(4.0), indexing="ij")
    mag_d, valid_d = depth_gradient_magnitude(1 + i + j)
    assert torch.allclose(mag_d[valid_d], torch.full((6,), math.sqrt(2), dtype=torch.float64))


def test_log_space():
    # log of rows [1, e, e^3] is [0, 1, 3]: the same magnitudes as RAMP
    mag, _ = depth_gradient_magnitude(_t([[1.0, math.e, math.e**3]] * 3), space="log_depth")
    torch.testing.assert_close(mag, _t([[1, 2, 0], [1, 2, 0], [0, 0, 0]]))
    # scale invariance
    mag2, _ = depth_gradient_magnitude(_t(RAMP) * 7.0, space="log_depth")
    mag1, _ = depth_gradient_magnitude(_t(RAMP), space="log_depth")
    torch.testing.assert_close(mag1, mag2)


def test_invalid_pixels_break_gradients():
    # GT 0 at (0, 2) removes the gradient at (0, 1); a mask False at (1, 0) removes (1, 0)
    # (its own pixel) and (0, 0) (its lower neighbour): left with (1, 1) = 2.
    depth = _t(RAMP)
    depth[0, 2] = 0.0
    mask = torch.ones(3, 3, dtype=torch.bool)
    mask[1, 0] = False
    mag, valid = depth_gradient_magnitude(depth, mask)
    assert valid.sum() == 1 and float(mag[1, 1]) == 2.0
    depth[0, 2] = float("nan")
    mag, valid = depth_gradient_magnitude(depth)
    assert torch.isfinite(mag).all() and valid.sum() == 3  # (0,0), (1,0), (1,1): mean 4/3
    assert gradient_stats(mag, valid).mean == pytest.approx(4 / 3)


def test_stats_hand_computed():
    mag, valid = depth_gradient_magnitude(_t(RAMP))
    stats = gradient_stats(mag, valid, num_bins=4, value_range=(0.0, 4.0))
    # values [1, 2, 1, 2]: mean 1.5; sorted [1, 1, 2, 2]: median 1.5, q0.9 at position 2.7 -> 2
    assert stats.mean == pytest.approx(1.5) and stats.num_valid == 4
    assert stats.quantiles[0.5] == pytest.approx(1.5) and stats.quantiles[0.9] == pytest.approx(2.0)
    assert stats.histogram.tolist() == [0, 2, 2, 0]
    np.testing.assert_allclose(stats.bin_edges, [0, 1, 2, 3, 4])
    assert stats.as_metrics() == pytest.approx({GRAD_MEAN: 1.5, GRAD_P50: 1.5, GRAD_P90: 2.0, GRAD_P99: 2.0})


def test_distance_hand_computed():
    pred = _t([1.0, 2.0, 1.0, 2.0])
    ok = torch.ones(4, dtype=torch.bool)
    # against all-ones: W1 = mean |sorted difference| = (0 + 0 + 1 + 1)/4 = 0.5; mean diff 0.5;
    # GT q99 = 1, P(pred > 1) = 0.5, P(gt > 1) = 0 -> spike excess 0.5
    out = gradient_distance(pred, ok, torch.ones(4, dtype=torch.float64), ok)
    assert out == pytest.approx({GRAD_MEAN_DIFF: 0.5, GRAD_WASSERSTEIN: 0.5, GRAD_SPIKE_EXCESS: 0.5})
    # against zeros (a constant GT): W1 = mean diff = 1.5, every predicted gradient is a spike
    out = gradient_distance(pred, ok, torch.zeros(4, dtype=torch.float64), ok)
    assert out == pytest.approx({GRAD_MEAN_DIFF: 1.5, GRAD_WASSERSTEIN: 1.5, GRAD_SPIKE_EXCESS: 1.0})


def test_compare_noisy_vs_smooth():
    i, j = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    gt = (2.0 + 0.05 * i + 0.02 * j).double()
    same = compare_depth_gradients(gt, gt)
    assert same[GRAD_WASSERSTEIN] == pytest.approx(0.0, abs=1e-12)
    assert same[GRAD_MEAN_DIFF] == pytest.approx(0.0, abs=1e-12)
    assert same[GRAD_MEAN] == pytest.approx(math.hypot(0.05, 0.02))
    g = torch.Generator().manual_seed(0)
    noisy = gt + 0.2 * (torch.rand(16, 16, generator=g, dtype=torch.float64) < 0.05)
    spiky = compare_depth_gradients(noisy, gt)
    assert spiky[GRAD_WASSERSTEIN] > 0.005 and spiky[GRAD_SPIKE_EXCESS] > 0.05 and spiky[GRAD_MEAN_DIFF] > 0
    assert all(name in METRIC_INFO for name in spiky)
    assert compare_depth_gradients(noisy, gt) == spiky  # deterministic


@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.parametrize("S", [1, 3])
def test_shapes(B, S):
    depth = torch.rand(B, S, 5, 7) + 0.5
    mag, valid = depth_gradient_magnitude(depth)
    assert mag.shape == valid.shape == (B, S, 5, 7) and mag.dtype == torch.float64
    assert not valid[..., -1, :].any() and not valid[..., :, -1].any()
    assert gradient_stats(mag, valid).num_valid == B * S * 4 * 6


def test_raises():
    with pytest.raises(ValueError, match="space"):
        depth_gradient_magnitude(torch.ones(3, 3), space="disparity")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="depth"):
        depth_gradient_magnitude(torch.ones(3))
    mag, valid = depth_gradient_magnitude(torch.zeros(3, 3))  # all invalid
    with pytest.raises(ValueError, match="magnitude: no valid gradient pixels"):
        gradient_stats(mag, valid)
    with pytest.raises(ValueError, match="gt"):
        compare_depth_gradients(torch.ones(3, 3), torch.ones(3, 4))
