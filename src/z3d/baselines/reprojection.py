"""Reprojection baseline (DECISIONS.md §11): source depth z-buffered into the target camera.

Every valid source pixel is unprojected with its source camera, projected into each target
camera and splatted to the nearest target pixel; where several points land on one pixel the
nearest one wins (a z-buffer: ``scatter_reduce(..., "amin")``, which is order-independent and
therefore deterministic). Target pixels that no source point reaches — disocclusions, areas
outside every source frustum, and cracks where the target samples the surface more densely
than the sources — are holes; by default each hole takes the depth of its nearest observed
pixel (``scipy.ndimage.distance_transform_edt`` indices, ties broken deterministically).
:attr:`ReprojectionOutput.is_observed` tells observed from filled pixels, which is what the
low-overlap analysis needs.

In the baseline the source depth is the 3DFM's prediction for the source views, in the units
of the poses (DECISIONS.md §5); any depth map works, e.g. GT for an upper bound.

Conventions: OpenCV cameras, ``cam_from_world`` world -> camera, ``K`` in pixels, pixel
``(i, j)`` centred at ``(u, v) = (j, i)``; depth is z-depth, 0 or non-finite = invalid. A target
with no observed pixel at all is returned as depth 0 everywhere (invalid, NaN-free).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import torch

from z3d.geometry import reproject_depth, validate_cam_from_world, validate_intrinsics
from z3d.geometry.rays import fill_nearest_values
from z3d.utils.shapes import check_shapes

__all__ = ["FillMode", "ReprojectionConfig", "ReprojectionOutput", "fill_nearest", "reproject_to_targets"]

FillMode = Literal["nearest", "none"]


@dataclass(frozen=True, kw_only=True)
class ReprojectionConfig:
    """Settings of the reprojection baseline.

    Attributes:
        fill: ``nearest``: holes take the depth of the nearest observed pixel; ``none``: holes
            stay 0 (invalid).
        min_depth: Points at target z-depth ``<= min_depth`` are dropped (behind the camera).
    """

    fill: FillMode = "nearest"
    min_depth: float = 0.0


@dataclass(frozen=True, kw_only=True)
class ReprojectionOutput:
    """Target depth of the reprojection baseline.

    Attributes:
        depth: Target z-depth (filled holes included; 0 where nothing could be filled).
        is_observed: True where some source point landed, False where the value was filled.

    Shapes:
        depth [(B,) S_tgt, H, W] float; is_observed [(B,) S_tgt, H, W] bool.
    """

    depth: torch.Tensor
    is_observed: torch.Tensor


def fill_nearest(depth: torch.Tensor, is_observed: torch.Tensor) -> torch.Tensor:
    """Give every unobserved pixel the value of its nearest observed pixel (Euclidean).

    An image without any observed pixel is returned as zeros.

    Shapes:
        depth, is_observed: [H, W] -> [H, W].
    """
    return fill_nearest_values(depth[None], is_observed)[0]


def _splat_one(
    depth_src: torch.Tensor,
    valid_src: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    image_size: tuple[int, int],
    min_depth: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Z-buffer all sources of one sample into all of its targets.

    Shapes:
        depth_src, valid_src: [S, H, W]; K_src: [S, 3, 3]; cam_from_world_src: [S, 4, 4];
        K_tgt: [S_tgt, 3, 3]; cam_from_world_tgt: [S_tgt, 4, 4]
        -> zbuf [S_tgt, H_tgt, W_tgt] (inf where empty), observed [S_tgt, H_tgt, W_tgt].
    """
    H_tgt, W_tgt = image_size
    num_tgt = K_tgt.shape[0]
    safe_depth = torch.where(valid_src, depth_src, torch.zeros_like(depth_src))
    # Broadcast sources [1, S] against targets [S_tgt, 1].
    uv, z = reproject_depth(
        safe_depth[None], K_src[None], cam_from_world_src[None], K_tgt[:, None], cam_from_world_tgt[:, None]
    )  # [S_tgt, S, H, W, 2], [S_tgt, S, H, W]
    col = torch.floor(uv[..., 0] + 0.5)  # nearest pixel centre
    row = torch.floor(uv[..., 1] + 0.5)
    hit = (
        valid_src[None]
        & torch.isfinite(z)
        & (z > min_depth)
        & torch.isfinite(col)
        & torch.isfinite(row)
        & (col >= 0)
        & (col < W_tgt)
        & (row >= 0)
        & (row < H_tgt)
    )  # [S_tgt, S, H, W]
    tgt_idx = torch.arange(num_tgt, device=z.device).view(num_tgt, 1, 1, 1).expand_as(z)
    flat = (tgt_idx * H_tgt + row.where(hit, 0).long()) * W_tgt + col.where(hit, 0).long()
    zbuf = torch.full((num_tgt * H_tgt * W_tgt,), torch.inf, dtype=z.dtype, device=z.device)
    zbuf = zbuf.scatter_reduce(0, flat[hit], z[hit], reduce="amin", include_self=True)
    zbuf = zbuf.view(num_tgt, H_tgt, W_tgt)  # [S_tgt, H_tgt, W_tgt]
    return zbuf, torch.isfinite(zbuf)


def reproject_to_targets(
    depth_src: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    *,
    valid_src: torch.Tensor | None = None,
    image_size: tuple[int, int] | None = None,
    config: ReprojectionConfig | None = None,
) -> ReprojectionOutput:
    """Predict target depth by z-buffered reprojection of source depth (DECISIONS.md §11).

    Args:
        depth_src: Source z-depth (the 3DFM's, in the poses' units).
        K_src: Source intrinsics in pixels.
        cam_from_world_src: Source poses (OpenCV, world -> camera).
        K_tgt: Target intrinsics in pixels.
        cam_from_world_tgt: Target poses (OpenCV, world -> camera).
        valid_src: Source pixels to use (default: depth finite and > 0; always intersected
            with that).
        image_size: Target ``(H, W)`` (default: the source size).
        config: Fill mode and near plane.

    Returns:
        The :class:`ReprojectionOutput` (depth in ``depth_src``'s dtype).

    Raises:
        ValueError: naming the field on bad shapes, dtypes or cameras.

    Shapes:
        depth_src, valid_src: [(B,) S, H, W]; K_src: [(B,) S, 3, 3]; cam_from_world_src:
        [(B,) S, 4, 4]; K_tgt: [(B,) S_tgt, 3, 3]; cam_from_world_tgt: [(B,) S_tgt, 4, 4]
        -> depth, is_observed [(B,) S_tgt, H_tgt, W_tgt].
    """
    config = config or ReprojectionConfig()
    if config.fill not in get_args(FillMode):
        raise ValueError(f"config.fill: expected one of {get_args(FillMode)}, got {config.fill!r}")
    if not isinstance(depth_src, torch.Tensor) or not depth_src.is_floating_point():
        raise ValueError("depth_src: expected a floating torch tensor")
    lead = "B S" if depth_src.ndim == 4 else "S"
    lead_tgt = "B S_tgt" if depth_src.ndim == 4 else "S_tgt"
    check_shapes(
        depth_src=(depth_src, f"{lead} H W"),
        valid_src=(valid_src, f"{lead} H W"),
        K_src=(K_src, f"{lead} 3 3"),
        cam_from_world_src=(cam_from_world_src, f"{lead} 4 4"),
        K_tgt=(K_tgt, f"{lead_tgt} 3 3"),
        cam_from_world_tgt=(cam_from_world_tgt, f"{lead_tgt} 4 4"),
    )
    if valid_src is not None and valid_src.dtype != torch.bool:
        raise ValueError(f"valid_src: expected dtype bool, got {valid_src.dtype}")
    validate_intrinsics(K_src, field="K_src")
    validate_intrinsics(K_tgt, field="K_tgt")
    validate_cam_from_world(cam_from_world_src, field="cam_from_world_src")
    validate_cam_from_world(cam_from_world_tgt, field="cam_from_world_tgt")

    dtype = depth_src.dtype
    valid = torch.isfinite(depth_src) & (depth_src > 0)
    if valid_src is not None:
        valid = valid & valid_src
    size = image_size or (int(depth_src.shape[-2]), int(depth_src.shape[-1]))
    cams = [x.to(dtype) for x in (K_src, cam_from_world_src, K_tgt, cam_from_world_tgt)]
    if depth_src.ndim == 3:  # unbatched: add and later drop a batch of one
        batched = [depth_src[None], valid[None], *(c[None] for c in cams)]
    else:
        batched = [depth_src, valid, *cams]

    depths, observed = [], []
    for d, v, ks, cs, kt, ct in zip(*batched):
        zbuf, is_observed = _splat_one(d, v, ks, cs, kt, ct, size, config.min_depth)
        out = torch.where(is_observed, zbuf, torch.zeros_like(zbuf))
        if config.fill == "nearest":
            out = torch.stack([fill_nearest(o, m) for o, m in zip(out, is_observed)])  # [S_tgt, H, W]
        depths.append(out)
        observed.append(is_observed)
    depth = torch.stack(depths)  # [B, S_tgt, H_tgt, W_tgt]
    is_observed = torch.stack(observed)  # [B, S_tgt, H_tgt, W_tgt]
    if depth_src.ndim == 3:
        depth, is_observed = depth[0], is_observed[0]
    return ReprojectionOutput(depth=depth, is_observed=is_observed)
