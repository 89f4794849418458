"""The pixel maps Z3D's pixel heads read beside the tokens: where the sources landed, and how far.

For each target the pipeline z-buffers the 3DFM's source depth into the target camera
(:func:`z3d.baselines.reprojection.reprojected_depth`); the error head
(:mod:`z3d.heads.error`) and the depth refiner (:mod:`z3d.heads.refine`) read three maps of it
(:func:`error_pixel_inputs`: where a point landed, the frozen DPT head's log confidence of the
estimate, the clamped log gap between the estimate and the landed depth) and, optionally, two
of the nearest landed pixel (:func:`fill_inputs`: its gap and the log distance to it), which
reach the pixels no source sees however far they are from a landed one.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage

__all__ = [
    "NUM_FILL_INPUTS",
    "NUM_PIXEL_INPUTS",
    "error_pixel_inputs",
    "fill_inputs",
    "landed_mask",
    "view_gap",
]

# landed mask, log confidence, clamped log(d̂ / landed depth) where landed (0 elsewhere)
NUM_PIXEL_INPUTS = 3
NUM_FILL_INPUTS = 2  # the nearest landed pixel's log gap, the log distance to it


def error_pixel_inputs(depth: torch.Tensor, conf: torch.Tensor, landed_depth: torch.Tensor) -> torch.Tensor:
    """The heads' pixel maps: landed mask, log confidence, clamped log(depth / landed depth).

    Args:
        depth: the point estimate (any units, > 0).
        conf: the DPT head's confidence of it (> 0).
        landed_depth: the sources' depth z-buffered into the target, 0 where none landed (the
            units of ``depth``).

    Shapes:
        depth, conf, landed_depth ``[..., H, W]`` (broadcast) -> ``[..., 3, H, W]``.
    """
    depth, conf, landed_depth = torch.broadcast_tensors(depth, conf, landed_depth)
    landed = landed_depth > 0
    gap = (depth.clamp_min(1e-6) / landed_depth.clamp_min(1e-6)).log().clamp(-1.0, 1.0)
    return torch.stack(
        [landed.float(), conf.clamp_min(1e-6).log(), torch.where(landed, gap, torch.zeros_like(gap))], dim=-3
    )


def landed_mask(pixels: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Where a source point landed: the pixel maps' mask channel, as a bool array of the same kind.

    Shapes:
        pixels ``[..., 3, H, W]`` (a tensor or an array) -> ``[..., H, W]``.
    """
    return pixels[..., 0, :, :] > 0.5


def fill_inputs(pixels: torch.Tensor) -> torch.Tensor:
    """Two maps of the nearest landed pixel: its clamped log gap and ``log1p(distance)``.

    The distance (Euclidean, in pixels, by :func:`scipy.ndimage.distance_transform_edt` on the
    CPU) is divided by ``log1p(max(H, W))``; a landed pixel reads its own gap and 0. A view with
    nothing landed reads gap 0 and distance 1 everywhere.

    Shapes:
        pixels ``[..., 3, H, W]`` (:func:`error_pixel_inputs`) -> ``[..., 2, H, W]``.
    """
    H, W = pixels.shape[-2:]
    flat = pixels.detach().reshape(-1, *pixels.shape[-3:]).float().cpu().numpy()  # [N, 3, H, W]
    out = np.zeros((flat.shape[0], NUM_FILL_INPUTS, H, W), dtype=np.float32)
    out[:, 1] = 1.0
    norm = np.log1p(max(H, W))
    for n, (view, landed) in enumerate(zip(flat, landed_mask(flat))):
        if not landed.any():
            continue
        distance, (rows, cols) = ndimage.distance_transform_edt(~landed, return_indices=True)
        out[n, 0] = view[2][rows, cols]
        out[n, 1] = np.log1p(distance) / norm
    return torch.from_numpy(out).to(pixels.device).reshape(*pixels.shape[:-3], NUM_FILL_INPUTS, H, W)


def view_gap(pixels: torch.Tensor) -> torch.Tensor:
    """Each view's mean ``|clamped log(d̂ / landed)|`` over its landed pixels; +inf where none landed.

    Shapes:
        pixels ``[..., 3, H, W]`` (:func:`error_pixel_inputs`) -> ``[...]``.
    """
    landed = landed_mask(pixels).float()
    count = landed.sum(dim=(-2, -1))
    total = (pixels[..., 2, :, :].float().abs() * landed).sum(dim=(-2, -1))
    return torch.where(count > 0, total / count.clamp_min(1.0), torch.full_like(total, float("inf")))
