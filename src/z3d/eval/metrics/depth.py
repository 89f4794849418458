"""Depth-map metrics on a mask: AbsRel, δ < 1.25^k and RMSE (paper §4, DATA_EVAL.md §2.4).

With ``a`` the (aligned) predicted depth and ``d`` the GT depth on the ``M`` valid pixels:

- AbsRel = (1/M) Σ |a_i - d_i| / d_i
- δ_k = (1/M) Σ 1[max(a_i / d_i, d_i / a_i) < 1.25^k], k = 1, 2, 3; a pixel with ``a_i <= 0``
  is never an inlier (its ratio is undefined, it is a failure)
- RMSE = sqrt((1/M) Σ (a_i - d_i)²), in the GT's units

Valid pixels are ``mask`` ∧ GT finite and > 0 ∧ prediction finite. Every metric is computed per
image (the last two dims) and returned with the leading shape ``[...]``; averaging over views
and scenes is the runner's job. An image with no valid pixel raises ``ValueError``: a metric
is never NaN.
"""

from __future__ import annotations

import torch

from z3d.eval.metrics._inputs import ArrayLike, as_bool_mask, as_float64, require_nonempty, valid_pixels
from z3d.eval.metrics.alignment import AlignmentConfig, align_with_config
from z3d.eval.metrics.names import ABS_REL, ALIGN_SCALE, ALIGN_SHIFT, DELTA1, DELTA2, DELTA3, NUM_VALID, RMSE
from z3d.utils.shapes import check_shapes

__all__ = [
    "ABS_REL",
    "DELTA1",
    "DELTA2",
    "DELTA3",
    "DEPTH_METRICS",
    "RMSE",
    "abs_rel",
    "delta_accuracy",
    "depth_metrics",
    "evaluate_depth",
    "rmse",
]

# The names :func:`depth_metrics` returns, in table order.
DEPTH_METRICS: tuple[str, ...] = (ABS_REL, DELTA1, DELTA2, DELTA3, RMSE)


def _prepare(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Convert to float64, check shapes, and return ``(pred, gt, valid)`` with no empty image."""
    pred, gt = as_float64(pred, field="pred"), as_float64(gt, field="gt")
    check_shapes(pred=(pred, "... H W"), gt=(gt, "... H W"))
    if pred.shape != gt.shape:
        raise ValueError(f"gt: shape {tuple(gt.shape)} differs from pred shape {tuple(pred.shape)}")
    valid = valid_pixels(pred, gt, as_bool_mask(mask, pred.shape))
    require_nonempty(valid)
    return pred, gt, valid


def _masked_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the valid pixels of each image.

    Shapes:
        values, valid: [..., H, W] -> [...].
    """
    total = torch.where(valid, values, torch.zeros_like(values)).flatten(-2).sum(-1)
    return total / valid.flatten(-2).sum(-1)


def _abs_rel(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    gt_safe = torch.where(valid, gt, torch.ones_like(gt))  # no 0-division off the mask
    return _masked_mean((pred - gt).abs() / gt_safe, valid)


def _delta(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, threshold: float) -> torch.Tensor:
    positive = valid & (pred > 0)
    pred_safe = torch.where(positive, pred, torch.ones_like(pred))
    gt_safe = torch.where(positive, gt, torch.ones_like(gt))
    ratio = torch.maximum(pred_safe / gt_safe, gt_safe / pred_safe)  # [..., H, W]
    inlier = positive & (ratio < threshold)
    return _masked_mean(inlier.to(pred.dtype), valid)


def _rmse(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return _masked_mean((pred - gt) ** 2, valid).sqrt()


def abs_rel(pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None) -> torch.Tensor:
    """Absolute relative error ``mean |a - d| / d`` per image.

    Args:
        pred: Aligned predicted depth ``a``.
        gt: GT depth ``d`` (invalid: 0, negative, non-finite).
        mask: Optional extra pixel mask.

    Returns:
        AbsRel per image, float64.

    Raises:
        ValueError: on mismatched shapes or an image without valid pixels.

    Shapes:
        pred, gt, mask: [..., H, W] -> [...].
    """
    return _abs_rel(*_prepare(pred, gt, mask))


def delta_accuracy(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None, *, threshold: float = 1.25
) -> torch.Tensor:
    """Fraction of valid pixels with ``max(a/d, d/a) < threshold`` (``a <= 0`` counts as outlier).

    Args:
        pred: Aligned predicted depth ``a``.
        gt: GT depth ``d``.
        mask: Optional extra pixel mask.
        threshold: ``1.25``, ``1.25**2`` or ``1.25**3`` for δ1, δ2, δ3.

    Returns:
        The inlier fraction in ``[0, 1]`` per image, float64.

    Raises:
        ValueError: on mismatched shapes or an image without valid pixels.

    Shapes:
        pred, gt, mask: [..., H, W] -> [...].
    """
    return _delta(*_prepare(pred, gt, mask), threshold)


def rmse(pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None) -> torch.Tensor:
    """Root-mean-square depth error per image, in the GT's units.

    Raises:
        ValueError: on mismatched shapes or an image without valid pixels.

    Shapes:
        pred, gt, mask: [..., H, W] -> [...].
    """
    return _rmse(*_prepare(pred, gt, mask))


def depth_metrics(pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None) -> dict[str, torch.Tensor]:
    """All depth metrics of :data:`DEPTH_METRICS` plus ``num_valid``, per image, without alignment.

    Args:
        pred: Aligned (or metric) predicted depth.
        gt: GT depth.
        mask: Optional extra pixel mask.

    Returns:
        ``{ABS_REL, DELTA1, DELTA2, DELTA3, RMSE, NUM_VALID: tensor [...]}`` (float64).

    Raises:
        ValueError: on mismatched shapes or an image without valid pixels.

    Shapes:
        pred, gt, mask: [..., H, W] -> each value [...].
    """
    pred, gt, valid = _prepare(pred, gt, mask)
    return {
        ABS_REL: _abs_rel(pred, gt, valid),
        DELTA1: _delta(pred, gt, valid, 1.25),
        DELTA2: _delta(pred, gt, valid, 1.25**2),
        DELTA3: _delta(pred, gt, valid, 1.25**3),
        RMSE: _rmse(pred, gt, valid),
        NUM_VALID: valid.flatten(-2).sum(-1).to(torch.float64),
    }


def evaluate_depth(
    pred: ArrayLike,
    gt: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    config: AlignmentConfig | None = None,
) -> dict[str, torch.Tensor]:
    """Align per image (DECISIONS.md §13) then score: the paper's depth protocol in one call.

    Alignment is fitted and scored on the same valid pixels.

    Args:
        pred: Raw predicted depth.
        gt: GT depth.
        mask: Optional extra pixel mask.
        config: Alignment settings (default: IRLS, 10 iterations).

    Returns:
        :func:`depth_metrics` of the aligned depth plus ``ALIGN_SCALE`` and ``ALIGN_SHIFT``.

    Shapes:
        pred, gt, mask: [..., H, W] -> each value [...].
    """
    alignment = align_with_config(pred, gt, mask, config=config or AlignmentConfig())
    metrics = depth_metrics(alignment.depth, gt, mask)
    metrics[ALIGN_SCALE] = alignment.scale
    metrics[ALIGN_SHIFT] = alignment.shift
    return metrics
