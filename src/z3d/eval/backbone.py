"""Evaluating a trained backbone: depth after per-view alignment, and relative camera errors.

Protocol (docs/models.md): for every scene of a split, ``sets_per_scene`` anchor views spread
evenly over its cameras; each anchor with ``num_views − 1`` overlapping views
(:class:`~z3d.data.view_sets.ViewSetDataset`, fixed seed) is one input set. Depth of every
view is aligned to GT by per-view IRLS scale and shift (DECISIONS.md §13) and scored with
AbsRel and δ < 1.25; the means are over views. Cameras are compared relative to view 0, so a
predicted view 0 that is not exactly the identity costs nothing: rotation error is the angle of
``R̂_rel^T R_rel``, translation error the angle between the predicted and GT relative
translation directions (scale-free), both in degrees and averaged over views 1..S−1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from z3d.data.sample import stack_views
from z3d.data.view_sets import ViewSetDataset, normalize_to_first_view
from z3d.eval.metrics.depth import evaluate_depth
from z3d.eval.metrics.names import ABS_REL, DELTA1, DELTA2
from z3d.geometry.cameras import to_homogeneous
from z3d.geometry.pose_encoding import pose_encoding_to_extri_intri
from z3d.utils.shapes import check_shapes

__all__ = [
    "FOV_ERR",
    "ROT_ERR",
    "TRANS_ERR",
    "BackboneEvalConfig",
    "evaluate_backbone",
    "relative_camera_errors",
]

ROT_ERR = "rot_err_deg"
TRANS_ERR = "trans_err_deg"
FOV_ERR = "fov_err_deg"


@dataclass(frozen=True, kw_only=True)
class BackboneEvalConfig:
    """Which view sets are scored.

    Attributes:
        num_views: views per input set.
        sets_per_scene: anchors per scene, spread evenly over its cameras.
        overlap_range: co-visibility of the other views with the anchor.
        batch_size: sets per forward pass.
        seed: seed of the view choice.
    """

    num_views: int = 4
    sets_per_scene: int = 4
    overlap_range: tuple[float, float] = (0.1, 0.95)
    batch_size: int = 4
    seed: int = 0


def _angle_deg(cos: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def relative_camera_errors(
    pred_cam_from_world: torch.Tensor, gt_cam_from_world: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation and translation-direction errors of views 1..S−1 relative to view 0, in degrees.

    Args:
        pred_cam_from_world: predicted world-to-camera transforms (OpenCV), any world frame.
        gt_cam_from_world: GT world-to-camera transforms (OpenCV).

    Returns:
        ``(rot_err, trans_err)``; a view whose GT relative translation is ~0 has NaN
        translation error.

    Shapes:
        pred_cam_from_world, gt_cam_from_world: [B, S, 4, 4] (or 3x4) -> [B, S-1] each.
    """
    check_shapes(pred=(pred_cam_from_world, "B S _ 4"), gt=(gt_cam_from_world, "B S _ 4"))

    def rel(T: torch.Tensor) -> torch.Tensor:
        T = to_homogeneous(T.double())
        R0, t0 = T[:, :1, :3, :3], T[:, :1, :3, 3:]
        R = T[:, 1:, :3, :3] @ R0.transpose(-1, -2)  # [B, S-1, 3, 3]
        t = T[:, 1:, :3, 3:] - R @ t0  # [B, S-1, 3, 1]
        return torch.cat([R, t], dim=-1)  # [B, S-1, 3, 4]

    pred, gt = rel(pred_cam_from_world), rel(gt_cam_from_world)
    trace = (pred[..., :3].transpose(-1, -2) @ gt[..., :3]).diagonal(dim1=-2, dim2=-1).sum(-1)
    rot_err = _angle_deg((trace - 1.0) / 2.0)
    tp, tg = pred[..., 3], gt[..., 3]  # [B, S-1, 3]
    norm_p, norm_g = tp.norm(dim=-1), tg.norm(dim=-1)
    cos = (tp * tg).sum(-1) / (norm_p * norm_g).clamp_min(1e-12)
    trans_err = torch.where(norm_g > 1e-6, _angle_deg(cos), torch.full_like(cos, math.nan))
    return rot_err, trans_err


@torch.no_grad()
def evaluate_backbone(
    model: nn.Module, root: str, split: str, *, config: BackboneEvalConfig | None = None
) -> dict[str, float]:
    """Score a VGGT-style backbone on a split (protocol in the module docstring).

    Args:
        model: a model whose forward returns ``depth`` and ``pose_enc`` (``VGGTOutput``).
        root: dataset root with mined scenes.
        split: ``"train"``, ``"test"`` or ``"ood"``.
        config: the view sets to score.

    Returns:
        Means over views of ``abs_rel``, ``delta1``, ``delta2`` (aligned depth), and of
        ``rot_err_deg``, ``trans_err_deg`` (views 1..S−1; absent for S = 1) and
        ``fov_err_deg``, plus ``num_sets`` and ``num_views``.
    """
    c = config or BackboneEvalConfig()
    dataset = ViewSetDataset(root, split, num_views=c.num_views, overlap_range=c.overlap_range, seed=c.seed)
    indices = []
    offsets = dataset.scene_offsets
    for start, stop in zip(offsets[:-1], offsets[1:]):
        count = min(c.sets_per_scene, int(stop - start))
        indices += np.linspace(start, stop - 1, count).round().astype(int).tolist()
    model.eval()
    device = next(model.parameters()).device
    sums: dict[str, list[float]] = {
        ABS_REL: [],
        DELTA1: [],
        DELTA2: [],
        ROT_ERR: [],
        TRANS_ERR: [],
        FOV_ERR: [],
    }
    for b in range(0, len(indices), c.batch_size):
        items = [dataset[i] for i in indices[b : b + c.batch_size]]
        batch = normalize_to_first_view(stack_views(items))  # [B, S, ...]
        out = model(batch.images.to(device))
        metrics = evaluate_depth(out.depth.float().cpu(), batch.depth, batch.valid)
        sums[ABS_REL] += metrics[ABS_REL].flatten().tolist()
        sums[DELTA1] += metrics[DELTA1].flatten().tolist()
        sums[DELTA2] += metrics[DELTA2].flatten().tolist()
        if out.pose_enc is None:
            continue
        pose_enc = out.pose_enc.float().cpu()
        H, W = batch.images.shape[-2:]
        pred_cfw, _ = pose_encoding_to_extri_intri(pose_enc, (H, W))
        fov_err = torch.rad2deg((pose_enc[..., 7:9] - batch.pose_enc[..., 7:9]).abs()).mean(-1)
        sums[FOV_ERR] += fov_err.flatten().tolist()
        if c.num_views > 1:
            rot, trans = relative_camera_errors(pred_cfw, batch.cam_from_first)
            sums[ROT_ERR] += rot.flatten().tolist()
            sums[TRANS_ERR] += [v for v in trans.flatten().tolist() if not math.isnan(v)]
    result = {key: float(np.mean(values)) for key, values in sums.items() if values}
    result.update(num_sets=len(indices), num_views=len(indices) * c.num_views)
    return result
