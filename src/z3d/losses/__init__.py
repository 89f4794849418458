"""Training losses (VGGT's recipe): camera, confidence-weighted depth and point-map losses.

Each loss returns ``(total, details)`` with its weights and options in a frozen config.
"""

from z3d.losses.camera import CameraLossConfig, camera_loss
from z3d.losses.depth import (
    ConfidenceLossConfig,
    confidence_regression_loss,
    depth_loss,
    multiscale_gradient_l1,
)
from z3d.losses.points import point_loss

__all__ = [
    "CameraLossConfig",
    "ConfidenceLossConfig",
    "camera_loss",
    "confidence_regression_loss",
    "depth_loss",
    "multiscale_gradient_l1",
    "point_loss",
]
