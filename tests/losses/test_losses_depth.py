"""Tests of the confidence-weighted regression loss and its depth form (hand-computed cases)."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.losses.depth import ConfidenceLossConfig, confidence_regression_loss, depth_loss


def _loss(pred, gt, conf, valid, **kw):
    return confidence_regression_loss(pred, gt, conf, valid, config=ConfidenceLossConfig(**kw))


def test_smoke():
    pred = torch.rand(2, 3, 8, 8, requires_grad=True)
    total, details = depth_loss(
        pred,
        torch.rand(2, 3, 8, 8),
        1 + torch.rand(2, 3, 8, 8),
        torch.ones(2, 3, 8, 8, dtype=torch.bool),
        config=ConfidenceLossConfig(),
    )
    total.backward()
    assert total.ndim == 0 and torch.isfinite(total)
    assert set(details) == {"depth/reg", "depth/grad", "depth/log_conf"}
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


@pytest.mark.parametrize(("B", "S"), [(1, 1), (2, 3)])
def test_shapes(B, S):
    shape = (B, S, 5, 6)
    total, details = depth_loss(
        torch.rand(shape),
        torch.rand(shape),
        torch.ones(shape),
        torch.ones(shape, dtype=torch.bool),
        config=ConfidenceLossConfig(),
    )
    assert total.shape == () and all(v.shape == () for v in details.values())


def test_numerics_hand_computed():
    # One 1x3 image: residuals (1, 0, -2), conf (2, 1, 1), all valid.
    pred = torch.tensor([[[[3.0, 1.0, 0.0]]]])[..., None]  # [1, 1, 1, 3, 1]
    gt = torch.tensor([[[[2.0, 1.0, 2.0]]]])[..., None]
    conf = torch.tensor([[[[2.0, 1.0, 1.0]]]])
    valid = torch.ones(1, 1, 1, 3, dtype=torch.bool)
    total, d = _loss(pred, gt, conf, valid, alpha=0.2, gradient_weight=0.5)
    reg = (2 * 1 + 1 * 0 + 1 * 2) / 3
    # Column differences of the residual: (0 - 1, -2 - 0) = (-1, -2); pair conf (1.5, 1).
    grad = (1.5 * 1 + 1.0 * 2) / 2
    log_conf = (math.log(2) + 0 + 0) / 3
    assert d["reg/reg"].item() == pytest.approx(reg)
    assert d["reg/grad"].item() == pytest.approx(grad)
    assert total.item() == pytest.approx(reg + 0.5 * grad - 0.2 * log_conf)


def test_invalid_pixels_are_ignored_even_if_not_finite():
    pred = torch.tensor([[[[1.0, 5.0, 1.0]]]])[..., None].requires_grad_(True)
    gt = torch.tensor([[[[1.0, float("nan"), 1.0]]]])[..., None]
    valid = torch.tensor([[[[True, False, True]]]])
    total, d = _loss(pred, gt, torch.ones(1, 1, 1, 3), valid)
    total.backward()
    assert d["reg/reg"].item() == 0.0 and d["reg/grad"].item() == 0.0  # no valid pair
    assert torch.isfinite(pred.grad).all() and pred.grad[0, 0, 0, 1, 0] == 0


def test_constant_offset_has_no_gradient_term():
    gt = torch.rand(1, 2, 6, 7, 1)
    total, d = _loss(gt + 0.3, gt, torch.ones(1, 2, 6, 7), torch.ones(1, 2, 6, 7, dtype=torch.bool))
    assert d["reg/reg"].item() == pytest.approx(0.3, rel=1e-5)
    assert d["reg/grad"].item() == pytest.approx(0.0, abs=1e-6)


def test_confidence_minimiser_is_alpha_over_error():
    # For a fixed residual e, c*e - alpha*log(c) is minimal at c = alpha / e.
    e, alpha = 0.05, 0.2
    cs = torch.linspace(1.0, 8.0, 141)
    losses = [
        _loss(
            torch.full((1, 1, 1, 1, 1), e),
            torch.zeros(1, 1, 1, 1, 1),
            c.view(1, 1, 1, 1),
            torch.ones(1, 1, 1, 1, dtype=torch.bool),
            alpha=alpha,
        )[0]
        for c in cs
    ]
    best = cs[int(torch.stack(losses).argmin())].item()
    assert best == pytest.approx(alpha / e, abs=0.06)


def test_empty_mask_gives_zero_not_nan():
    pred = torch.rand(1, 1, 4, 4, requires_grad=True)
    total, _ = depth_loss(
        pred,
        torch.rand(1, 1, 4, 4),
        torch.ones(1, 1, 4, 4),
        torch.zeros(1, 1, 4, 4, dtype=torch.bool),
        config=ConfidenceLossConfig(),
    )
    total.backward()
    assert total.item() == 0.0 and torch.isfinite(pred.grad).all()


def test_raises():
    ok = torch.ones(1, 2, 4, 4)
    valid = torch.ones(1, 2, 4, 4, dtype=torch.bool)
    cfg = ConfidenceLossConfig()
    with pytest.raises(ValueError, match="gt_depth"):
        depth_loss(ok, torch.ones(1, 3, 4, 4), ok, valid, config=cfg)
    with pytest.raises(ValueError, match="valid"):
        depth_loss(ok, ok, ok, valid.float(), config=cfg)
    with pytest.raises(ValueError, match="alpha"):
        ConfidenceLossConfig(alpha=-1.0)


def test_multiscale_gradient_l1_hand_computed_and_scale_free():
    from z3d.losses import multiscale_gradient_l1

    # A ramp of slope 1 along W: |∇r| is 1 on the 16 x 15 column pairs, 0 on the 15 x 16 row
    # pairs, so 0.5 at full resolution; average-pooled by 2 (4) the slope is 2 (4): 1 (2).
    ramp = torch.arange(16.0).repeat(16, 1)[None, None]  # [1, 1, 16, 16]
    assert float(multiscale_gradient_l1(ramp, scales=(1,))) == pytest.approx(0.5)
    assert float(multiscale_gradient_l1(ramp)) == pytest.approx((0.5 + 1.0 + 2.0) / 3)
    # A constant offset of the log-depth residual (a global depth scale) costs nothing.
    assert float(multiscale_gradient_l1(torch.full((2, 3, 8, 8), 0.7))) == 0.0
    assert float(multiscale_gradient_l1(ramp + 5.0)) == pytest.approx(float(multiscale_gradient_l1(ramp)))
    r = torch.randn(2, 1, 8, 8, requires_grad=True)
    multiscale_gradient_l1(r).backward()
    assert r.grad is not None and float(r.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="scales"):
        multiscale_gradient_l1(ramp, scales=(0,))
