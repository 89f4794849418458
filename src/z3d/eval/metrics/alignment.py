"""Scale-and-shift alignment of predicted depth to ground truth (DECISIONS.md §13, DATA_EVAL.md §2).

The paper aligns every predicted depth map ``d̂`` to the ground truth ``d`` before scoring it:
``a = s·d̂ + t``, fitted on the valid GT pixels of that view. Modes (:data:`AlignMode`):

- ``irls`` (default): robust L1 fit by iteratively reweighted least squares, the
  "Weiszfeld method" of the paper: start from least squares, then 10 times set
  ``w_i = 1 / max(|s x_i + t - y_i|, ε)`` and re-solve the weighted normal equations.
  ``ε = eps_rel · median(|y|)`` keeps the weights finite on exactly fitted pixels.
- ``lstsq``: closed-form least squares on ``[x, 1]`` (MiDaS / Marigold).
- ``scale_only``: least-squares scale, ``s = Σxy / Σx²``, ``t = 0``.
- ``median``: ``s = median(y) / median(x)``, ``t = 0``.
- ``none``: ``s = 1``, ``t = 0`` (metric predictions, or pseudo-GT that is already aligned).

Degenerate inputs (documented behaviour, all tested):

- No valid pixel in an image: :func:`align_depth` raises ``ValueError`` (no NaN is ever returned).
- Constant prediction or constant GT on the valid pixels, or fewer than 2 pixels: the shift is
  not identifiable (constant prediction) or the affine fit would return ``s = 0`` and copy the
  GT mean, a perfect score whatever was predicted (constant GT). ``irls`` and ``lstsq`` then
  fall back to the same loss with ``t = 0`` (IRLS scale-only, resp. least-squares scale-only).
- ``median`` with ``median(x) = 0`` falls back to least-squares scale-only.
- A prediction that is 0 on every valid pixel has no scale: the identity ``(1, 0)`` is used.

Each fallback sets :attr:`Alignment.is_fallback` for that image.

Valid pixels: ``mask`` ∧ GT finite and > 0 ∧ prediction finite (non-finite predictions carry
no value to fit; they stay non-finite in the aligned output).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import torch

from z3d.eval.metrics._inputs import (
    ArrayLike,
    as_bool_mask,
    as_float64,
    median_1d,
    require_nonempty,
    valid_pixels,
)
from z3d.utils.shapes import check_shapes

__all__ = [
    "ALIGN_MODES",
    "AlignMode",
    "Alignment",
    "AlignmentConfig",
    "align_depth",
    "align_with_config",
    "irls_scale",
    "irls_scale_shift",
    "lstsq_scale_shift",
    "median_scale",
    "scale_only",
]

AlignMode = Literal["irls", "lstsq", "scale_only", "median", "none"]
ALIGN_MODES: tuple[str, ...] = get_args(AlignMode)

# A variance below this fraction of the mean square counts as "constant" (float32 rounding of a
# constant map converted to float64 gives exactly 0; this also catches near-constant sums).
_CONSTANT_RTOL = 1e-12


@dataclass(frozen=True, kw_only=True)
class AlignmentConfig:
    """How predicted depth is aligned before depth and point-cloud metrics (DECISIONS.md §13).

    Attributes:
        mode: Which estimator (see the module docstring).
        num_iters: IRLS reweighting iterations (§13: 10).
        eps_rel: IRLS residual floor relative to ``median(|gt|)``.
    """

    mode: AlignMode = "irls"
    num_iters: int = 10
    eps_rel: float = 1e-6


@dataclass(frozen=True, kw_only=True)
class Alignment:
    """Aligned depth and the fitted per-image parameters.

    Shapes:
        depth [..., H, W] float64 (metrics are computed in float64); scale, shift [...] float64;
        is_fallback [...] bool.
    """

    depth: torch.Tensor
    scale: torch.Tensor
    shift: torch.Tensor
    is_fallback: torch.Tensor


# --------------------------------------------------------------------------- 1-D estimators


def _is_constant(v: torch.Tensor) -> bool:
    """Whether a 1-D float64 tensor has (relatively) zero variance."""
    var = ((v - v.mean()) ** 2).mean()
    return bool(var <= _CONSTANT_RTOL * (v**2).mean())


def _weighted_scale_shift(
    x: torch.Tensor, y: torch.Tensor, w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Minimise ``Σ w (s x + t - y)²``; ``None`` when the weighted variance of ``x`` vanishes.

    Uses the centred form ``s = cov_w(x, y) / var_w(x)``, ``t = ȳ_w - s x̄_w``, which is the
    solution of the 2x2 normal equations without their cancellation.
    """
    w_sum = w.sum()
    x_mean = (w * x).sum() / w_sum
    y_mean = (w * y).sum() / w_sum
    dx = x - x_mean
    var = (w * dx * dx).sum()
    if not bool(var > _CONSTANT_RTOL * (w * x * x).sum()):
        return None
    s = (w * dx * (y - y_mean)).sum() / var
    return s, y_mean - s * x_mean


def scale_only(x: ArrayLike, y: ArrayLike) -> tuple[float, float]:
    """Least-squares scale ``s = Σxy / Σx²`` with ``t = 0``; identity if ``x`` is all zero.

    Shapes:
        x, y: [N] (valid pixels only) -> (scale, shift) floats.
    """
    x, y = as_float64(x, field="x").reshape(-1), as_float64(y, field="y").reshape(-1)
    xx = (x * x).sum()
    if not bool(xx > 0):
        return 1.0, 0.0
    return float((x * y).sum() / xx), 0.0


def median_scale(x: ArrayLike, y: ArrayLike) -> tuple[float, float]:
    """Median scaling ``s = median(y) / median(x)``, ``t = 0`` (falls back to :func:`scale_only`
    when ``median(x) = 0``).

    Shapes:
        x, y: [N] (valid pixels only) -> (scale, shift) floats.
    """
    x, y = as_float64(x, field="x").reshape(-1), as_float64(y, field="y").reshape(-1)
    mx = median_1d(x)
    if not bool(mx != 0):
        return scale_only(x, y)
    return float(median_1d(y) / mx), 0.0


def lstsq_scale_shift(x: ArrayLike, y: ArrayLike) -> tuple[float, float]:
    """Closed-form least squares ``min Σ (s x + t - y)²``.

    Falls back to :func:`scale_only` when fewer than 2 pixels are given or ``x`` or ``y`` is
    constant (see the module docstring).

    Shapes:
        x, y: [N] (valid pixels only) -> (scale, shift) floats.
    """
    x, y = as_float64(x, field="x").reshape(-1), as_float64(y, field="y").reshape(-1)
    if x.numel() < 2 or _is_constant(x) or _is_constant(y):
        return scale_only(x, y)
    fit = _weighted_scale_shift(x, y, torch.ones_like(x))
    if fit is None:
        return scale_only(x, y)
    return float(fit[0]), float(fit[1])


def _residual_floor(y: torch.Tensor, eps_rel: float) -> float:
    """IRLS weight floor ``ε = eps_rel · median(|y|)`` (``eps_rel`` itself if that is 0)."""
    scale = float(median_1d(y.abs()))
    return eps_rel * scale if scale > 0 else eps_rel


def irls_scale(
    x: ArrayLike, y: ArrayLike, *, num_iters: int = 10, eps_rel: float = 1e-6
) -> tuple[float, float]:
    """Robust (L1) scale-only fit by Weiszfeld IRLS, started from :func:`scale_only`; ``t = 0``.

    Shapes:
        x, y: [N] (valid pixels only) -> (scale, shift) floats.
    """
    x, y = as_float64(x, field="x").reshape(-1), as_float64(y, field="y").reshape(-1)
    s, _ = scale_only(x, y)
    if not bool((x * x).sum() > 0):
        return s, 0.0
    eps = _residual_floor(y, eps_rel)
    for _ in range(num_iters):
        w = 1.0 / (s * x - y).abs().clamp_min(eps)
        s = float((w * x * y).sum() / (w * x * x).sum())
    return s, 0.0


def irls_scale_shift(
    x: ArrayLike, y: ArrayLike, *, num_iters: int = 10, eps_rel: float = 1e-6
) -> tuple[float, float]:
    """Robust (L1) scale-and-shift fit by Weiszfeld IRLS (DECISIONS.md §13).

    Starts from :func:`lstsq_scale_shift`; each of ``num_iters`` iterations sets
    ``w_i = 1 / max(|s x_i + t - y_i|, ε)`` and solves the weighted least-squares problem.
    Falls back to :func:`irls_scale` on the degenerate inputs of :func:`lstsq_scale_shift`.

    Args:
        x: Predicted depth on the valid pixels.
        y: GT depth on the same pixels.
        num_iters: Reweighting iterations.
        eps_rel: Residual floor relative to ``median(|y|)``.

    Returns:
        ``(scale, shift)``.

    Shapes:
        x, y: [N] -> (scale, shift) floats.
    """
    x, y = as_float64(x, field="x").reshape(-1), as_float64(y, field="y").reshape(-1)
    if x.numel() < 2 or _is_constant(x) or _is_constant(y):
        return irls_scale(x, y, num_iters=num_iters, eps_rel=eps_rel)
    fit = _weighted_scale_shift(x, y, torch.ones_like(x))
    if fit is None:
        return irls_scale(x, y, num_iters=num_iters, eps_rel=eps_rel)
    s, t = fit
    eps = _residual_floor(y, eps_rel)
    for _ in range(num_iters):
        w = 1.0 / (s * x + t - y).abs().clamp_min(eps)
        new_fit = _weighted_scale_shift(x, y, w)
        if new_fit is None:  # all weight on one x value: keep the last well-posed iterate
            break
        s, t = new_fit
    return float(s), float(t)


# --------------------------------------------------------------------------- entry point


def _fit_one(
    x: torch.Tensor, y: torch.Tensor, *, mode: AlignMode, num_iters: int, eps_rel: float
) -> tuple[float, float, bool]:
    """Fit one image's valid pixels; return ``(scale, shift, is_fallback)``."""
    zero_pred = not bool((x * x).sum() > 0)
    if mode == "none":
        return 1.0, 0.0, False
    if mode == "scale_only":
        s, t = scale_only(x, y)
        return s, t, zero_pred
    if mode == "median":
        s, t = median_scale(x, y)
        return s, t, bool(median_1d(x) == 0)
    degenerate = x.numel() < 2 or _is_constant(x) or _is_constant(y)
    if mode == "lstsq":
        s, t = lstsq_scale_shift(x, y)
    else:
        s, t = irls_scale_shift(x, y, num_iters=num_iters, eps_rel=eps_rel)
    return s, t, degenerate or zero_pred


def align_depth(
    pred: ArrayLike,
    gt: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    mode: AlignMode = "irls",
    num_iters: int = 10,
    eps_rel: float = 1e-6,
) -> Alignment:
    """Align predicted depth to GT depth per image: ``a = s · pred + t``.

    One ``(s, t)`` is fitted per ``[H, W]`` map (DECISIONS.md §13: per target view). To fit one
    pair jointly over several views, pass them as one map, e.g. ``pred.reshape(S * H, W)``.

    Args:
        pred: Predicted depth (any affine-invariant depth; invalid = non-finite).
        gt: GT z-depth (invalid = 0, negative or non-finite).
        mask: Optional extra pixel mask (e.g. an eroded object mask).
        mode: The estimator, see :data:`AlignMode` and the module docstring.
        num_iters: IRLS iterations (``irls`` only).
        eps_rel: IRLS residual floor relative to ``median(|gt|)`` (``irls`` only).

    Returns:
        The :class:`Alignment`: aligned depth on all pixels (the fit uses valid pixels only),
        scale, shift and the per-image fallback flag.

    Raises:
        ValueError: naming the field on mismatched shapes, an unknown ``mode``, or an image with
            no valid pixel.

    Shapes:
        pred, gt, mask: [..., H, W] -> depth [..., H, W]; scale, shift, is_fallback [...].
    """
    if mode not in ALIGN_MODES:
        raise ValueError(f"mode: expected one of {ALIGN_MODES}, got {mode!r}")
    pred, gt = as_float64(pred, field="pred"), as_float64(gt, field="gt")
    check_shapes(pred=(pred, "... H W"), gt=(gt, "... H W"))
    if pred.shape != gt.shape:
        raise ValueError(f"gt: shape {tuple(gt.shape)} differs from pred shape {tuple(pred.shape)}")
    valid = valid_pixels(pred, gt, as_bool_mask(mask, pred.shape))
    require_nonempty(valid)

    batch_shape = pred.shape[:-2]
    flat_pred = pred.reshape(-1, *pred.shape[-2:])  # [N, H, W]
    flat_gt = gt.reshape(-1, *gt.shape[-2:])  # [N, H, W]
    flat_valid = valid.reshape(-1, *valid.shape[-2:])  # [N, H, W]
    params = [
        _fit_one(p[v], g[v], mode=mode, num_iters=num_iters, eps_rel=eps_rel)
        for p, g, v in zip(flat_pred, flat_gt, flat_valid)
    ]
    scale = torch.tensor([p[0] for p in params], dtype=torch.float64, device=pred.device).reshape(batch_shape)
    shift = torch.tensor([p[1] for p in params], dtype=torch.float64, device=pred.device).reshape(batch_shape)
    is_fallback = torch.tensor([p[2] for p in params], dtype=torch.bool, device=pred.device).reshape(
        batch_shape
    )

    aligned = scale[..., None, None] * pred + shift[..., None, None]  # [..., H, W]
    return Alignment(depth=aligned, scale=scale, shift=shift, is_fallback=is_fallback)


def align_with_config(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None, *, config: AlignmentConfig
) -> Alignment:
    """:func:`align_depth` with the settings of an :class:`AlignmentConfig`.

    Shapes:
        as :func:`align_depth`.
    """
    return align_depth(pred, gt, mask, mode=config.mode, num_iters=config.num_iters, eps_rel=config.eps_rel)
