"""VGGT's confidence-weighted (aleatoric) regression loss, and its depth-map form.

For a dense prediction ``X̂`` with confidence ``Σ > 0`` and ground truth ``X`` on the valid
pixels (VGGT, Wang et al. 2025, eq. 3)::

    L = mean_valid[ Σ ⊙ ‖X̂ − X‖ ] + λ_grad · mean_valid[ Σ ⊙ ‖∇X̂ − ∇X‖ ] − α · mean_valid[ log Σ ]

``‖·‖`` is the Euclidean norm over channels (the absolute value for depth), and ``∇`` is a
forward finite difference along rows and columns, kept only where both pixels are valid. The
confidence trades the residual against ``−α log Σ``: on pixels it cannot fit the model may lower
``Σ`` (VGGT's heads give ``Σ = 1 + exp(·) >= 1``), and the minimiser ``Σ = α / ‖X̂ − X‖`` makes
``Σ`` an inverse-error estimate usable at test time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from z3d.utils.shapes import check_shapes

__all__ = ["ConfidenceLossConfig", "confidence_regression_loss", "depth_loss", "multiscale_gradient_l1"]


@dataclass(frozen=True, kw_only=True)
class ConfidenceLossConfig:
    """Settings of :func:`confidence_regression_loss`.

    Attributes:
        alpha: weight of the ``−log Σ`` term (VGGT: 0.2 for depth and point maps).
        gradient_weight: weight of the finite-difference gradient term.
    """

    alpha: float = 0.2
    gradient_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.alpha < 0 or self.gradient_weight < 0:
            raise ValueError(
                f"ConfidenceLossConfig: alpha ({self.alpha}) and gradient_weight "
                f"({self.gradient_weight}) must be >= 0"
            )


def _channel_norm(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last dim (``|x|`` for one channel, which is cheaper).

    Shapes:
        x [..., C] -> [...].
    """
    return x[..., 0].abs() if x.shape[-1] == 1 else torch.linalg.vector_norm(x, dim=-1)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over ``mask`` (0, not NaN, when the mask is empty; keeps the graph)."""
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / mask.sum().clamp_min(1)


def _gradient_term(residual: torch.Tensor, conf: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``mean Σ ‖∇(X̂ − X)‖`` over the valid pixel pairs of both image axes.

    ``∇X̂ − ∇X = ∇(X̂ − X)``, so differencing the residual once serves both. Each pair is
    weighted by the mean confidence of its two pixels.

    Shapes:
        residual [..., H, W, C], conf [..., H, W], valid [..., H, W] -> scalar.
    """
    total = residual.new_zeros(())
    count = residual.new_zeros(())
    for dim in (-3, -2):  # rows (H), then columns (W) of [..., H, W, C]
        n = residual.shape[dim]
        if n < 2:
            continue
        diff = residual.narrow(dim, 1, n - 1) - residual.narrow(dim, 0, n - 1)  # [..., H', W', C]
        cdim = dim + 1  # the same axis of the channel-less [..., H, W] tensors
        pair_conf = 0.5 * (conf.narrow(cdim, 1, n - 1) + conf.narrow(cdim, 0, n - 1))  # [..., H', W']
        pair_valid = valid.narrow(cdim, 1, n - 1) & valid.narrow(cdim, 0, n - 1)  # [..., H', W']
        term = pair_conf * _channel_norm(diff)
        total = total + torch.where(pair_valid, term, torch.zeros_like(term)).sum()
        count = count + pair_valid.sum()
    return total / count.clamp_min(1)


def confidence_regression_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    conf: torch.Tensor,
    valid: torch.Tensor,
    *,
    config: ConfidenceLossConfig,
    name: str = "reg",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The aleatoric regression loss of the module docstring for any number of channels.

    Computed in float32 whatever the input dtype (the heads may run under bf16 autocast).
    GT values off the ``valid`` mask are never read into the loss (they may be non-finite).

    Args:
        pred: prediction ``X̂``.
        gt: ground truth ``X``.
        conf: confidence ``Σ`` (positive).
        valid: pixels with ground truth.
        config: ``alpha`` and ``gradient_weight``.
        name: prefix of the detail keys.

    Returns:
        ``(total, details)`` with details ``{name}/reg``, ``{name}/grad``, ``{name}/log_conf``
        (the mean ``log Σ``) as detached scalars.

    Raises:
        ValueError: naming the field on mismatched shapes or a non-boolean ``valid``.

    Shapes:
        pred, gt [..., H, W, C]; conf, valid [..., H, W] -> scalar.
    """
    check_shapes(
        pred=(pred, "... H W C"), gt=(gt, "... H W C"), conf=(conf, "... H W"), valid=(valid, "... H W")
    )
    if pred.shape != gt.shape:
        raise ValueError(f"gt: shape {tuple(gt.shape)} differs from pred shape {tuple(pred.shape)}")
    if conf.shape != pred.shape[:-1] or valid.shape != pred.shape[:-1]:
        raise ValueError(
            f"conf/valid: shapes {tuple(conf.shape)}, {tuple(valid.shape)} must equal pred's "
            f"{tuple(pred.shape[:-1])} without its channel dim"
        )
    if valid.dtype != torch.bool:
        raise ValueError(f"valid: expected dtype torch.bool, got {valid.dtype}")
    pred, conf = pred.float(), conf.float()
    gt = torch.where(valid[..., None], gt.float(), pred.detach())  # no NaN/inf off the mask
    residual = pred - gt  # [..., H, W, C]
    reg = _masked_mean(conf * _channel_norm(residual), valid)
    log_conf = _masked_mean(torch.log(conf), valid)
    grad = _gradient_term(residual, conf, valid) if config.gradient_weight > 0 else residual.new_zeros(())
    total = reg + config.gradient_weight * grad - config.alpha * log_conf
    details = {
        f"{name}/reg": reg.detach(),
        f"{name}/grad": grad.detach(),
        f"{name}/log_conf": log_conf.detach(),
    }
    return total, details


def depth_loss(
    depth: torch.Tensor,
    gt_depth: torch.Tensor,
    conf: torch.Tensor,
    valid: torch.Tensor,
    *,
    config: ConfidenceLossConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """VGGT's depth loss: :func:`confidence_regression_loss` on z-depth maps.

    Args:
        depth: predicted depth (scene-normalised units).
        gt_depth: GT depth in the same units.
        conf: the depth head's confidence.
        valid: pixels with GT depth.
        config: loss settings.

    Returns:
        ``(total, details)``; detail keys start with ``depth/``.

    Shapes:
        depth, gt_depth, conf, valid: B S H W -> scalar.
    """
    check_shapes(
        depth=(depth, "B S H W"),
        gt_depth=(gt_depth, "B S H W"),
        conf=(conf, "B S H W"),
        valid=(valid, "B S H W"),
    )
    return confidence_regression_loss(
        depth[..., None], gt_depth[..., None], conf, valid, config=config, name="depth"
    )


def multiscale_gradient_l1(residual: torch.Tensor, *, scales: Sequence[int] = (1, 2, 4)) -> torch.Tensor:
    """Mean over ``scales`` of the mean ``|∇r|`` of a residual map, average-pooled to each scale.

    On a log-depth residual ``r = log d̂ − log d`` this is the gradient-matching term of MiDaS
    (Ranftl et al. 2020) without its mask: ``∇ log d̂ − ∇ log d``, zero for any global depth
    scale, so it penalises edges that are missing or misplaced rather than a wrong scale.

    Args:
        residual: the residual maps.
        scales: average-pooling factors (1: full resolution); a scale that leaves fewer than
            2 pixels along both axes adds a zero term.

    Shapes:
        residual [..., H, W] -> scalar.
    """
    if not scales or min(scales) < 1:
        raise ValueError(f"scales: need positive pooling factors, got {tuple(scales)}")
    height, width = residual.shape[-2:]
    flat = residual.reshape(-1, 1, height, width)  # [N, 1, H, W]
    terms = []
    for scale in scales:
        pooled = flat if scale == 1 else F.avg_pool2d(flat, scale)  # [N, 1, H/s, W/s]
        maps = pooled[:, 0, :, :, None]  # [N, h, w, 1]
        ones = torch.ones(maps.shape[:-1], dtype=maps.dtype, device=maps.device)
        terms.append(_gradient_term(maps, ones, ones.bool()))
    return torch.stack(terms).mean()
