"""Tests for z3d.eval.metrics.alignment: hand-computed fits, robustness, degenerate inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from z3d.eval.metrics.alignment import (
    ALIGN_MODES,
    AlignmentConfig,
    align_depth,
    align_with_config,
    irls_scale,
    irls_scale_shift,
    lstsq_scale_shift,
    median_scale,
    scale_only,
)


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def test_smoke():
    pred = torch.rand(4, 5) + 0.5
    out = align_depth(pred, 2 * pred + 1)
    assert out.depth.shape == (4, 5)
    assert out.scale.shape == () and out.shift.shape == ()


def test_lstsq_hand_computed():
    # x = [0, 1, 2], y = [1, 3, 4]: x̄ = 1, ȳ = 8/3, cov = (-1)(1 - 8/3) + (1)(4 - 8/3) = 3,
    # var = 2 -> s = 3/2, t = 8/3 - 3/2 = 7/6.
    s, t = lstsq_scale_shift(_t([0, 1, 2]), _t([1, 3, 4]))
    assert s == pytest.approx(1.5, abs=1e-12)
    assert t == pytest.approx(7 / 6, abs=1e-12)
    out = align_depth(_t([[0, 1, 2]]), _t([[1, 3, 4]]), mode="lstsq")
    # aligned = [7/6, 8/3, 25/6]
    torch.testing.assert_close(out.depth, _t([[7 / 6, 8 / 3, 25 / 6]]))
    assert not bool(out.is_fallback)


def test_scale_only_hand_computed():
    # s = Σxy / Σx² = (1*2 + 2*5) / (1 + 4) = 12/5
    assert scale_only(_t([1, 2]), _t([2, 5])) == pytest.approx((2.4, 0.0))


def test_median_hand_computed():
    # median(x) = 2.5, median(y) = (4 + 7)/2 = 5.5 -> s = 2.2 (the outlier 100 does not matter)
    assert median_scale(_t([1, 2, 3, 4]), _t([2, 4, 7, 100])) == pytest.approx((2.2, 0.0))


def test_irls_scale_converges_to_l1_scale():
    # With x = 1 everywhere the L1 scale is median(y) = 2 (least squares would give mean 13/3).
    s, t = irls_scale(_t([1, 1, 1]), _t([1, 2, 10]))
    assert s == pytest.approx(2.0, abs=1e-6) and t == 0.0


def test_irls_robust_to_outliers_lstsq_is_not():
    x = torch.linspace(1, 5, 50, dtype=torch.float64)
    y = 2 * x + 1
    y[[5, 20, 40]] += 50.0  # 3 gross outliers out of 50
    s_ls, t_ls = lstsq_scale_shift(x, y)
    s_irls, t_irls = irls_scale_shift(x, y)
    assert abs(s_ls - 2) > 0.3 or abs(t_ls - 1) > 3  # least squares is dragged away
    assert s_irls == pytest.approx(2.0, abs=1e-5)
    assert t_irls == pytest.approx(1.0, abs=1e-5)
    out = align_depth(x.reshape(5, 10), y.reshape(5, 10))  # default mode is irls
    assert float(out.scale) == pytest.approx(s_irls)


def test_irls_exact_fit_is_stable():
    x = torch.linspace(0.5, 3, 20, dtype=torch.float64)
    s, t = irls_scale_shift(x, 3 * x - 0.2)
    assert s == pytest.approx(3.0, abs=1e-9) and t == pytest.approx(-0.2, abs=1e-9)


@pytest.mark.parametrize("mode", ["lstsq", "irls"])
def test_constant_gt_falls_back_to_scale_only(mode):
    # The affine fit would return s = 0, t = 3: a "perfect" constant map whatever the prediction.
    pred, gt = _t([[1, 2, 4]]), _t([[3, 3, 3]])
    out = align_depth(pred, gt, mode=mode)
    assert bool(out.is_fallback)
    assert float(out.shift) == 0.0
    if mode == "lstsq":
        # s = Σxy/Σx² = 3 * 7 / 21 = 1
        assert float(out.scale) == pytest.approx(1.0)
    else:
        # L1 scale = weighted median of 3/x with weights x: 0.75 (IRLS approaches it from LS = 1)
        assert 0.75 <= float(out.scale) < 1.0
        s, _ = irls_scale(pred.reshape(-1), gt.reshape(-1), num_iters=300)
        assert s == pytest.approx(0.75, abs=1e-3)
    assert torch.isfinite(out.depth).all()


@pytest.mark.parametrize("mode", ["lstsq", "irls"])
def test_constant_prediction_falls_back(mode):
    # x = 2 everywhere: the shift is not identifiable. scale-only: s = Σ2y / Σ4 = 12/12 = 1 (lstsq);
    # L1: median(y / 2) = 1 (irls).
    out = align_depth(_t([[2, 2, 2]]), _t([[1, 2, 3]]), mode=mode)
    assert bool(out.is_fallback)
    assert float(out.scale) == pytest.approx(1.0, abs=1e-6) and float(out.shift) == 0.0


def test_zero_prediction_identity():
    out = align_depth(torch.zeros(2, 2), torch.ones(2, 2), mode="scale_only")
    assert float(out.scale) == 1.0 and float(out.shift) == 0.0 and bool(out.is_fallback)


def test_median_zero_falls_back():
    # median(x) = 0 -> scale-only LS: Σxy / Σx² = (-1*1 + 0 + 1*3)/2 = 1
    out = align_depth(_t([[-1, 0, 1]]), _t([[1, 2, 3]]), mode="median")
    assert float(out.scale) == pytest.approx(1.0) and bool(out.is_fallback)


def test_invalid_pixels_excluded():
    pred = _t([[0, 1, 2, 50, 60, 70, float("nan")]])
    gt = _t([[1, 3, 4, 0, float("nan"), float("inf"), 5]])
    out = align_depth(pred, gt, mode="lstsq")
    assert float(out.scale) == pytest.approx(1.5) and float(out.shift) == pytest.approx(7 / 6)
    # an explicit mask removes pixels too
    mask = torch.tensor([[True, True, True, True, True, True, False]])
    out2 = align_depth(pred, gt, mask, mode="lstsq")
    assert float(out2.scale) == pytest.approx(1.5)
    assert torch.isnan(out.depth[0, -1])  # a NaN prediction stays NaN in the output


def test_mode_none():
    pred = torch.rand(3, 3)
    out = align_depth(pred, torch.ones(3, 3), mode="none")
    torch.testing.assert_close(out.depth, pred.double())


@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("S", [1, 2])
def test_shapes(B, S):
    g = torch.Generator().manual_seed(B * 10 + S)
    pred = torch.rand(B, S, 6, 7, generator=g) + 0.1
    scale = torch.rand(B, S, 1, 1, generator=g) + 0.5
    gt = scale * pred + 0.3
    for mode in ALIGN_MODES:
        out = align_depth(pred, gt, mode=mode)
        assert out.depth.shape == (B, S, 6, 7) and out.depth.dtype == torch.float64
        assert out.scale.shape == (B, S) and out.shift.shape == (B, S) and out.is_fallback.shape == (B, S)
    out = align_depth(pred, gt, mode="lstsq")
    torch.testing.assert_close(out.scale, scale[..., 0, 0].double())
    torch.testing.assert_close(out.shift, torch.full((B, S), 0.3, dtype=torch.float64))
    # per image = the same as fitting that image alone
    single = align_depth(pred[-1, -1], gt[-1, -1], mode="irls")
    assert float(single.scale) == pytest.approx(float(align_depth(pred, gt).scale[-1, -1]))


def test_numpy_input():
    pred = np.array([[0.0, 1.0, 2.0]], dtype=np.float32)
    out = align_depth(pred, np.array([[1.0, 3.0, 4.0]]), mode="lstsq")
    assert isinstance(out.depth, torch.Tensor)
    assert float(out.scale) == pytest.approx(1.5)


def test_raises():
    with pytest.raises(ValueError, match="mask: no valid pixels"):
        align_depth(torch.ones(2, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="batch index"):
        gt = torch.ones(2, 2, 2)
        gt[1] = float("nan")
        align_depth(torch.ones(2, 2, 2), gt)
    with pytest.raises(ValueError, match="mask: no valid pixels"):
        align_depth(torch.ones(2, 2), torch.ones(2, 2), torch.zeros(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="gt"):
        align_depth(torch.ones(2, 2), torch.ones(2, 3))
    with pytest.raises(ValueError, match="pred"):
        align_depth(torch.ones(4), torch.ones(4))
    with pytest.raises(ValueError, match="mode"):
        align_depth(torch.ones(2, 2), torch.ones(2, 2), mode="l2")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mask: expected dtype bool"):
        align_depth(torch.ones(2, 2), torch.ones(2, 2), torch.ones(2, 2))
    with pytest.raises(ValueError, match="pred: expected a torch tensor"):
        align_depth([[1.0]], torch.ones(1, 1))  # type: ignore[arg-type]


def test_config_and_determinism():
    g = torch.Generator().manual_seed(3)
    pred = torch.rand(2, 8, 8, generator=g) + 0.2
    gt = 1.7 * pred + 0.4 + 0.05 * torch.randn(2, 8, 8, generator=g)
    a = align_with_config(pred, gt, config=AlignmentConfig())
    b = align_depth(pred, gt, mode="irls", num_iters=10)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.scale, b.scale)
    assert all(math.isfinite(v) for v in a.scale.tolist())


def test_a_wider_irls_floor_keeps_the_fit_stable_under_float_rounding_of_the_prediction() -> None:
    """With ε = 1e-6·median the weights 1/|r| of nearly fitted pixels explode and a 1e-7 change of
    the prediction moves the fit ten times as much; with 1e-3 it moves it far less (docs/evaluation.md)."""
    gen = torch.Generator().manual_seed(0)
    x = 1 + 4 * torch.rand(5000, generator=gen, dtype=torch.float64)
    y = 1.3 * x + 0.2 + 0.05 * torch.randn(5000, generator=gen, dtype=torch.float64) ** 3  # heavy tails
    moved = x * (1 + 1e-7 * torch.randn(5000, generator=gen, dtype=torch.float64))
    change = {
        eps: abs(irls_scale_shift(x, y, eps_rel=eps)[0] - irls_scale_shift(moved, y, eps_rel=eps)[0])
        for eps in (1e-6, 1e-3)
    }
    assert change[1e-3] < 1e-8 and change[1e-6] > 10 * change[1e-3]
    assert abs(irls_scale_shift(x, y, eps_rel=1e-3)[0] - 1.3) < 1e-3  # still the robust fit
