"""Depth-gradient statistics behind the paper's smoothness figure ("Depth gradient analysis").

The paper shows that depth diffused in pixel space (DD) has "pronounced gradient spikes" that
Z3D's latent diffusion does not. We quantify it with forward finite differences

    g_x[i, j] = d[i, j+1] - d[i, j],   g_y[i, j] = d[i+1, j] - d[i, j],   |∇d| = sqrt(g_x² + g_y²)

defined at pixel ``(i, j)`` only where ``(i, j)``, ``(i, j+1)`` and ``(i+1, j)`` are all valid
(so the last row and column never are, and no difference crosses a hole). ``space="log_depth"``
differentiates ``log d`` instead, which makes the statistics scale-invariant.

From the valid magnitudes: :func:`gradient_stats` (histogram, mean, quantiles, pooled over every
image passed), and :func:`gradient_distance` between a prediction's and the GT's distributions:
the difference of means, the 1-D Wasserstein distance (``scipy.stats.wasserstein_distance``)
and the spike excess, the fraction of predicted gradients above the GT's ``spike_quantile``
(0.99) minus the GT's own fraction above it (> 0: more spikes than the GT).

Empty input (no valid gradient pixel) raises ``ValueError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import torch

from z3d.eval.metrics._inputs import ArrayLike, as_bool_mask, as_float64, valid_pixels
from z3d.eval.metrics.names import (
    GRAD_MEAN,
    GRAD_MEAN_DIFF,
    GRAD_P50,
    GRAD_P90,
    GRAD_P99,
    GRAD_SPIKE_EXCESS,
    GRAD_WASSERSTEIN,
)
from z3d.utils.shapes import check_shapes

__all__ = [
    "GradientSpace",
    "GradientStats",
    "compare_depth_gradients",
    "depth_gradient_magnitude",
    "gradient_distance",
    "gradient_stats",
]

GradientSpace = Literal["depth", "log_depth"]
# The quantiles :meth:`GradientStats.as_metrics` reports, with their metric names.
_QUANTILE_NAMES: dict[float, str] = {0.5: GRAD_P50, 0.9: GRAD_P90, 0.99: GRAD_P99}


@dataclass(frozen=True, kw_only=True)
class GradientStats:
    """Distribution of valid gradient magnitudes.

    Attributes:
        mean: Mean magnitude.
        quantiles: Magnitude at each of the quantiles 0.5, 0.9, 0.99 (linear interpolation).
        histogram: Counts per bin.
        bin_edges: Bin edges (``len(histogram) + 1`` values).
        num_valid: Number of valid gradient pixels.
    """

    mean: float
    quantiles: dict[float, float]
    histogram: np.ndarray
    bin_edges: np.ndarray
    num_valid: int

    def as_metrics(self) -> dict[str, float]:
        """``{GRAD_MEAN, GRAD_P50, GRAD_P90, GRAD_P99}``."""
        return {GRAD_MEAN: self.mean, **{name: self.quantiles[q] for q, name in _QUANTILE_NAMES.items()}}


def depth_gradient_magnitude(
    depth: ArrayLike, mask: ArrayLike | None = None, *, space: GradientSpace = "depth"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward-difference gradient magnitude ``|∇d|`` and where it is defined.

    Args:
        depth: Depth maps (valid: finite and > 0).
        mask: Optional extra pixel mask.
        space: Differentiate ``depth`` or ``log_depth``.

    Returns:
        ``(magnitude, valid)``: magnitude float64, 0 where not valid.

    Raises:
        ValueError: naming the field on a bad shape or an unknown ``space``.

    Shapes:
        depth, mask: [..., H, W] -> magnitude [..., H, W], valid [..., H, W] bool.
    """
    if space not in get_args(GradientSpace):
        raise ValueError(f"space: expected one of {get_args(GradientSpace)}, got {space!r}")
    d = as_float64(depth, field="depth")
    check_shapes(depth=(d, "... H W"))
    ok = torch.isfinite(d) & (d > 0)
    m = as_bool_mask(mask, d.shape)
    if m is not None:
        ok = ok & m
    d = torch.where(ok, d, torch.ones_like(d))  # keep invalid values out of the arithmetic
    if space == "log_depth":
        d = d.log()
    gx = d[..., :-1, 1:] - d[..., :-1, :-1]  # [..., H-1, W-1]
    gy = d[..., 1:, :-1] - d[..., :-1, :-1]  # [..., H-1, W-1]
    inner_ok = ok[..., :-1, :-1] & ok[..., :-1, 1:] & ok[..., 1:, :-1]  # [..., H-1, W-1]
    magnitude = torch.zeros_like(d)
    valid = torch.zeros_like(ok)
    magnitude[..., :-1, :-1] = torch.where(inner_ok, torch.sqrt(gx**2 + gy**2), torch.zeros_like(gx))
    valid[..., :-1, :-1] = inner_ok
    return magnitude, valid


def _valid_values(magnitude: ArrayLike, valid: ArrayLike, *, field: str) -> np.ndarray:
    """The valid magnitudes as a 1-D numpy array; ``ValueError`` naming ``field`` if none."""
    mag = as_float64(magnitude, field=field)
    ok = as_bool_mask(valid, mag.shape, field=f"{field} valid")
    values = mag[ok].cpu().numpy()
    if values.size == 0:
        raise ValueError(f"{field}: no valid gradient pixels (need 2x2 neighbourhoods of valid depth)")
    return values


def gradient_stats(
    magnitude: ArrayLike,
    valid: ArrayLike,
    *,
    num_bins: int = 64,
    value_range: tuple[float, float] | None = None,
) -> GradientStats:
    """Histogram, mean and quantiles of the valid gradient magnitudes, pooled over all images.

    Args:
        magnitude: From :func:`depth_gradient_magnitude`.
        valid: Its validity mask.
        num_bins: Histogram bins.
        value_range: Histogram range (default: min to max of the values); pass the same range
            for the methods of one figure.

    Returns:
        The :class:`GradientStats`.

    Shapes:
        magnitude, valid: [..., H, W] (any shape, equal).
    """
    values = _valid_values(magnitude, valid, field="magnitude")
    histogram, bin_edges = np.histogram(values, bins=num_bins, range=value_range)
    return GradientStats(
        mean=float(values.mean()),
        quantiles={q: float(np.quantile(values, q)) for q in _QUANTILE_NAMES},
        histogram=histogram,
        bin_edges=bin_edges,
        num_valid=int(values.size),
    )


def gradient_distance(
    pred_magnitude: ArrayLike,
    pred_valid: ArrayLike,
    gt_magnitude: ArrayLike,
    gt_valid: ArrayLike,
    *,
    spike_quantile: float = 0.99,
) -> dict[str, float]:
    """Distance between the predicted and GT gradient-magnitude distributions.

    Args:
        pred_magnitude: Predicted ``|∇d|``.
        pred_valid: Its validity mask.
        gt_magnitude: GT ``|∇d|``.
        gt_valid: Its validity mask.
        spike_quantile: GT quantile that defines a "spike".

    Returns:
        ``{GRAD_MEAN_DIFF: mean_pred - mean_gt, GRAD_WASSERSTEIN: W1(pred, gt),
        GRAD_SPIKE_EXCESS: P(pred > q_gt) - P(gt > q_gt)}``.

    Shapes:
        any shapes (pred and GT may differ; each pair with its mask).
    """
    from scipy.stats import wasserstein_distance  # scipy.stats takes seconds to import: only on use

    pred = _valid_values(pred_magnitude, pred_valid, field="pred_magnitude")
    gt = _valid_values(gt_magnitude, gt_valid, field="gt_magnitude")
    threshold = float(np.quantile(gt, spike_quantile))
    return {
        GRAD_MEAN_DIFF: float(pred.mean() - gt.mean()),
        GRAD_WASSERSTEIN: float(wasserstein_distance(pred, gt)),
        GRAD_SPIKE_EXCESS: float(np.mean(pred > threshold) - np.mean(gt > threshold)),
    }


def compare_depth_gradients(
    pred: ArrayLike,
    gt: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    space: GradientSpace = "depth",
    spike_quantile: float = 0.99,
) -> dict[str, float]:
    """Gradient statistics of a prediction and their distance to the GT's, on the same pixels.

    Both maps are differentiated on the pixels valid for the depth metrics (``mask`` ∧ GT
    finite and > 0 ∧ prediction finite), additionally requiring a positive prediction.

    Args:
        pred: Predicted (aligned) depth.
        gt: GT depth.
        mask: Optional extra pixel mask.
        space: ``depth`` or ``log_depth``.
        spike_quantile: See :func:`gradient_distance`.

    Returns:
        The prediction's ``GRAD_MEAN``, ``GRAD_P50``, ``GRAD_P90``, ``GRAD_P99`` and the
        :func:`gradient_distance` entries.

    Shapes:
        pred, gt, mask: [..., H, W].
    """
    p, g = as_float64(pred, field="pred"), as_float64(gt, field="gt")
    check_shapes(pred=(p, "... H W"), gt=(g, "... H W"))
    if p.shape != g.shape:
        raise ValueError(f"gt: shape {tuple(g.shape)} differs from pred shape {tuple(p.shape)}")
    common = valid_pixels(p, g, as_bool_mask(mask, p.shape)) & (p > 0)
    pred_mag, pred_ok = depth_gradient_magnitude(p, common, space=space)
    gt_mag, gt_ok = depth_gradient_magnitude(g, common, space=space)
    stats = gradient_stats(pred_mag, pred_ok)
    distance = gradient_distance(pred_mag, pred_ok, gt_mag, gt_ok, spike_quantile=spike_quantile)
    return {**stats.as_metrics(), **distance}
