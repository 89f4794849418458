"""Tests of the camera loss: Huber over refinement iterations, weighted gamma^(K-k)."""

from __future__ import annotations

import pytest
import torch

from z3d.losses.camera import CameraLossConfig, camera_loss


def _huber(x: float, delta: float) -> float:
    return 0.5 * x * x if abs(x) <= delta else delta * (abs(x) - 0.5 * delta)


@pytest.mark.parametrize(("B", "S"), [(1, 1), (2, 4)])
def test_shapes_and_smoke(B, S):
    preds = [torch.randn(B, S, 9, requires_grad=True) for _ in range(3)]
    total, details = camera_loss(preds, torch.randn(B, S, 9), config=CameraLossConfig())
    total.backward()
    assert total.shape == ()
    assert set(details) == {"camera/translation", "camera/rotation", "camera/fov"}
    assert all(p.grad is not None for p in preds)


def test_numerics_iteration_weights():
    gt = torch.zeros(1, 1, 9)
    # Iteration 1 is off by 1.0 in t_x only; iteration 2 by 0.05 in fov_h only.
    first = gt.clone()
    first[..., 0] = 1.0
    second = gt.clone()
    second[..., 7] = 0.05
    cfg = CameraLossConfig(
        gamma=0.6, huber_delta=0.1, weight_translation=1.0, weight_rotation=1.0, weight_fov=0.5
    )
    total, details = camera_loss([first, second], gt, config=cfg)
    it1 = _huber(1.0, 0.1) / 3  # mean over the 3 translation entries
    it2 = 0.5 * _huber(0.05, 0.1) / 2  # fov part: mean over 2 entries, weight 0.5
    assert total.item() == pytest.approx(0.6 * it1 + 1.0 * it2)
    assert details["camera/fov"].item() == pytest.approx(_huber(0.05, 0.1) / 2)  # last iteration
    assert details["camera/translation"].item() == 0.0


def test_later_iterations_count_more():
    gt = torch.zeros(1, 2, 9)
    err = torch.full((1, 2, 9), 0.5)
    early, _ = camera_loss([err, gt], gt, config=CameraLossConfig())
    late, _ = camera_loss([gt, err], gt, config=CameraLossConfig())
    assert late > early > 0


def test_raises():
    with pytest.raises(ValueError, match="pose_enc_list"):
        camera_loss([], torch.zeros(1, 1, 9), config=CameraLossConfig())
    with pytest.raises(ValueError, match=r"pose_enc_list\[0\]"):
        camera_loss([torch.zeros(1, 2, 9)], torch.zeros(1, 3, 9), config=CameraLossConfig())
    with pytest.raises(ValueError, match="gamma"):
        CameraLossConfig(gamma=0.0)
