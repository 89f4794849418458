"""Tests of the point-map loss: Euclidean residuals in the first camera's frame."""

from __future__ import annotations

import pytest
import torch

from z3d.losses.depth import ConfidenceLossConfig
from z3d.losses.points import point_loss


@pytest.mark.parametrize(("B", "S"), [(1, 1), (2, 2)])
def test_shapes_and_smoke(B, S):
    pred = torch.randn(B, S, 4, 5, 3, requires_grad=True)
    total, details = point_loss(
        pred,
        torch.randn(B, S, 4, 5, 3),
        torch.ones(B, S, 4, 5),
        torch.ones(B, S, 4, 5, dtype=torch.bool),
        config=ConfidenceLossConfig(),
    )
    total.backward()
    assert total.shape == () and set(details) == {"points/reg", "points/grad", "points/log_conf"}
    assert torch.isfinite(pred.grad).all()


def test_numerics_euclidean_residual():
    # Residual (3, 4, 0) on both pixels -> norm 5; identical residuals -> zero gradient term.
    gt = torch.zeros(1, 1, 1, 2, 3)
    pred = gt + torch.tensor([3.0, 4.0, 0.0])
    conf = torch.tensor([[[[1.0, 3.0]]]])
    total, d = point_loss(
        pred, gt, conf, torch.ones(1, 1, 1, 2, dtype=torch.bool), config=ConfidenceLossConfig(alpha=0.5)
    )
    assert d["points/reg"].item() == pytest.approx((1 * 5 + 3 * 5) / 2)
    assert d["points/grad"].item() == pytest.approx(0.0)
    assert total.item() == pytest.approx(10.0 - 0.5 * torch.log(torch.tensor(3.0)).item() / 2)


def test_raises():
    pts = torch.zeros(1, 1, 2, 2, 3)
    with pytest.raises(ValueError, match="points_first"):
        point_loss(
            torch.zeros(1, 1, 2, 2, 2),
            pts,
            torch.ones(1, 1, 2, 2),
            torch.ones(1, 1, 2, 2, dtype=torch.bool),
            config=ConfidenceLossConfig(),
        )
