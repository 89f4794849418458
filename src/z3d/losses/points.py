"""VGGT's point-map loss: the confidence-weighted regression loss on 3D points.

The point head predicts, for every pixel of every view, the 3D point in the *first camera's*
frame (OpenCV: x right, y down, z forward), at the scene-normalised scale; the residual norm
is the Euclidean distance between predicted and GT points (see :mod:`z3d.losses.depth`).
"""

from __future__ import annotations

import torch

from z3d.losses.depth import ConfidenceLossConfig, confidence_regression_loss
from z3d.utils.shapes import check_shapes

__all__ = ["point_loss"]


def point_loss(
    points_first: torch.Tensor,
    gt_points_first: torch.Tensor,
    conf: torch.Tensor,
    valid: torch.Tensor,
    *,
    config: ConfidenceLossConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Confidence-weighted point-map loss in the first camera's frame.

    Args:
        points_first: predicted points, first-camera frame, scene-normalised.
        gt_points_first: GT points in the same frame and units.
        conf: the point head's confidence.
        valid: pixels with GT depth.
        config: loss settings.

    Returns:
        ``(total, details)``; detail keys start with ``points/``.

    Shapes:
        points_first, gt_points_first: B S H W 3; conf, valid: B S H W -> scalar.
    """
    check_shapes(
        points_first=(points_first, "B S H W 3"),
        gt_points_first=(gt_points_first, "B S H W 3"),
        conf=(conf, "B S H W"),
        valid=(valid, "B S H W"),
    )
    return confidence_regression_loss(
        points_first, gt_points_first, conf, valid, config=config, name="points"
    )
