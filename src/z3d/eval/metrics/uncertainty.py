"""How well a per-pixel uncertainty ranks the error: Spearman's correlation over a view's pixels."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["error_rank_correlation", "spearman"]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN when either side is constant."""
    from scipy.stats import spearmanr

    if x.size < 3 or np.all(x == x[0]) or np.all(y == y[0]):
        return float("nan")
    return float(spearmanr(x, y).statistic)


def error_rank_correlation(
    uncertainty: torch.Tensor, depth: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor
) -> float:
    """Spearman of ``uncertainty`` with ``|depth − gt_depth|`` over each view's valid pixels, averaged.

    The depth as predicted (in the GT's units, before the per-view alignment of the depth
    metrics), as ``z3d analyze z3d``'s uncertainty row measures it. Views with fewer than 3
    valid pixels or a constant side are skipped; NaN when none is left.

    Shapes:
        uncertainty, depth, gt_depth, valid [S_tgt, H, W] -> float.
    """
    rhos = []
    for v in range(depth.shape[0]):
        ok = valid[v] & torch.isfinite(depth[v]) & torch.isfinite(uncertainty[v])
        if int(ok.sum()) < 3:
            continue
        error = (depth[v] - gt_depth[v]).abs()[ok].double().numpy()
        rho = spearman(uncertainty[v][ok].double().numpy(), error)
        if np.isfinite(rho):
            rhos.append(rho)
    return float(np.mean(rhos)) if rhos else float("nan")
