"""VGGT's camera loss: Huber on the 9-d ``absT_quaR_FoV`` encoding, over every refinement step.

The camera head refines its estimate ``K`` times; iteration ``k`` (1-based) is weighted by
``γ^(K−k)`` so the final estimate counts most (VGGT: γ = 0.6). The translation, quaternion and
field-of-view parts get separate weights. GT encodings are expressed relative to the first
camera (world frame = first camera, see :mod:`z3d.train.backbone_task`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from z3d.utils.shapes import check_shapes

__all__ = ["CameraLossConfig", "camera_loss"]


@dataclass(frozen=True, kw_only=True)
class CameraLossConfig:
    """Settings of :func:`camera_loss`.

    Attributes:
        gamma: decay of the weight of earlier refinement iterations.
        huber_delta: Huber transition point (quadratic below, linear above).
        weight_translation / weight_rotation / weight_fov: weights of the three parts.
    """

    gamma: float = 0.6
    huber_delta: float = 0.1
    weight_translation: float = 1.0
    weight_rotation: float = 1.0
    weight_fov: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"CameraLossConfig: gamma must be in (0, 1], got {self.gamma}")
        if self.huber_delta <= 0:
            raise ValueError(f"CameraLossConfig: huber_delta must be positive, got {self.huber_delta}")


def camera_loss(
    pose_enc_list: Sequence[torch.Tensor],
    gt_pose_enc: torch.Tensor,
    *,
    config: CameraLossConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted Huber loss of every refinement iteration's pose encoding.

    Args:
        pose_enc_list: the camera head's activated estimate after each iteration (the last one
            is the prediction); ``[t (3), quat xyzw (4), fov_h, fov_w]``.
        gt_pose_enc: GT encodings, relative to the first camera, scene-normalised translation.
        config: loss settings.

    Returns:
        ``(total, details)`` with detached ``camera/translation``, ``camera/rotation`` and
        ``camera/fov`` of the last iteration.

    Raises:
        ValueError: naming the field on an empty list or mismatched shapes.

    Shapes:
        pose_enc_list: K x [B, S, 9]; gt_pose_enc: [B, S, 9] -> scalar.
    """
    if not pose_enc_list:
        raise ValueError("pose_enc_list: expected at least one iteration's estimate")
    check_shapes(
        gt_pose_enc=(gt_pose_enc, "B S 9"),
        **{f"pose_enc_list[{k}]": (p, "B S 9") for k, p in enumerate(pose_enc_list)},
    )
    gt = gt_pose_enc.float()
    num_iters = len(pose_enc_list)
    total = gt.new_zeros(())
    parts: dict[str, torch.Tensor] = {}
    for k, pred in enumerate(pose_enc_list, start=1):
        pred = pred.float()

        def huber(lo: int, hi: int, p: torch.Tensor = pred) -> torch.Tensor:
            return F.huber_loss(p[..., lo:hi], gt[..., lo:hi], delta=config.huber_delta)

        parts = {"translation": huber(0, 3), "rotation": huber(3, 7), "fov": huber(7, 9)}
        step = (
            config.weight_translation * parts["translation"]
            + config.weight_rotation * parts["rotation"]
            + config.weight_fov * parts["fov"]
        )
        total = total + config.gamma ** (num_iters - k) * step
    return total, {f"camera/{key}": value.detach() for key, value in parts.items()}
