"""Pinhole projection, depth unprojection and camera rays (pure torch functions).

Conventions (project-wide, OpenCV): camera x right, y down, z forward; ``K`` in pixels with
skew ``K[0, 1]`` allowed; pixel (row i, col j) has its centre at ``(u, v) = (j, i) +
pixel_offset`` (default 0: integer pixel centres, so a centred principal point is
``((W-1)/2, (H-1)/2)``). VGGT's official unprojection also uses integer indices (offset 0) but
with principal point ``(W/2, H/2)`` (see ``pose_encoding``). Depth is z-depth (camera-space z).

Leading batch dimensions (``...``) broadcast between arguments; float32 and float64 are both
supported and the result has the promoted dtype of the inputs.
"""

from __future__ import annotations

import torch

from z3d.geometry.cameras import check_rigid_shape, invert_rigid
from z3d.utils.shapes import check_shapes

__all__ = ["camera_rays", "pixel_grid", "project_points", "reproject_depth", "unproject_depth"]

# Guard against division by an exactly-zero depth in ``project_points``; points with z <= 0 are
# the caller's to mask (the returned ``z`` tells them apart).
_MIN_ABS_Z = 1e-12


def pixel_grid(
    H: int,
    W: int,
    *,
    pixel_offset: float = 0.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Pixel coordinates ``(u, v) = (col + pixel_offset, row + pixel_offset)``.

    Args:
        H: Image height in pixels.
        W: Image width in pixels.
        pixel_offset: Added to both coordinates (0: OpenCV integer centres; 0.5: corner origin).
        device: Output device.
        dtype: Output dtype (default: torch's default float dtype).

    Returns:
        ``grid`` with ``grid[i, j] = (j + pixel_offset, i + pixel_offset)``.

    Shapes:
        -> [H, W, 2] (last axis: u = column, v = row).
    """
    dtype = dtype or torch.get_default_dtype()
    v, u = torch.meshgrid(
        torch.arange(H, device=device, dtype=dtype),
        torch.arange(W, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1) + pixel_offset  # [H, W, 2]


def _normalised_coords(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-plane coordinates ``(x/z, y/z)`` of pixels ``uv`` under an upper-triangular ``K``.

    Shapes:
        uv: [..., H, W, 2]; K: [..., 3, 3] -> [..., H, W, 2].
    """
    k = K[..., None, None, :, :]  # [..., 1, 1, 3, 3]
    y_n = (uv[..., 1] - k[..., 1, 2]) / k[..., 1, 1]
    x_n = (uv[..., 0] - k[..., 0, 2] - k[..., 0, 1] * y_n) / k[..., 0, 0]
    return torch.stack([x_n, y_n], dim=-1)  # [..., H, W, 2]


def _apply_rigid(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``R p + t`` for rigid ``T`` and points with one extra point axis.

    Shapes:
        T: [..., 4, 4] or [..., 3, 4]; points: [..., N, 3] -> [..., N, 3].
    """
    # One [N, 3] x [3, 3] matmul per batch element, not N 3x3 mat-vec products (~4x faster).
    R_T = T[..., :3, :3].transpose(-1, -2)  # [..., 3, 3]
    t = T[..., None, :3, 3]  # [..., 1, 3]
    return points @ R_T + t  # [..., N, 3]


def unproject_depth(
    depth: torch.Tensor,
    K: torch.Tensor,
    *,
    world_from_cam: torch.Tensor | None = None,
    pixel_offset: float = 0.0,
) -> torch.Tensor:
    """Lift a z-depth map to 3D points: ``p_cam = depth * K^-1 [u, v, 1]``.

    Invalid depth (0 or non-finite) is not masked: it gives the camera centre (0) or non-finite
    points, so mask with the caller's ``valid``.

    Args:
        depth: z-depth per pixel.
        K: Intrinsics in pixels (upper triangular).
        world_from_cam: If given, points are returned in the world frame, else in the camera frame.
        pixel_offset: See :func:`pixel_grid`.

    Returns:
        Points per pixel.

    Shapes:
        depth: [..., H, W]; K: [..., 3, 3]; world_from_cam: [..., 4, 4] or [..., 3, 4]
        -> [..., H, W, 3].
    """
    check_shapes(depth=(depth, "... H W"), K=(K, "... 3 3"))
    H, W = depth.shape[-2:]
    uv = pixel_grid(H, W, pixel_offset=pixel_offset, device=depth.device, dtype=depth.dtype)
    xy = _normalised_coords(uv, K)  # [..., H, W, 2]
    xy, d = torch.broadcast_tensors(xy, depth[..., None])  # [..., H, W, 2] each
    points = torch.cat([xy * d, d[..., :1]], dim=-1)  # [..., H, W, 3]
    if world_from_cam is None:
        return points
    check_rigid_shape(world_from_cam, field="world_from_cam")
    flat = points.reshape(*points.shape[:-3], H * W, 3)  # [..., H*W, 3]
    world = _apply_rigid(world_from_cam, flat)  # [..., H*W, 3]
    return world.reshape(*world.shape[:-2], H, W, 3)  # [..., H, W, 3]


def project_points(
    points_world: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a pinhole camera.

    Points with ``z <= 0`` are behind the camera; their ``uv`` is finite but meaningless (mask
    with ``z > 0``). An exactly-zero ``z`` is replaced by a tiny positive value in the division.

    Args:
        points_world: Points in the world frame.
        K: Intrinsics in pixels.
        cam_from_world: World-to-camera rigid transform (OpenCV).

    Returns:
        ``(uv, z)``: pixel coordinates in ``K``'s frame (u = column, v = row; under the default
        convention pixel (i, j) has its centre at uv = (j, i)) and camera-frame z-depth.

    Shapes:
        points_world: [..., N, 3]; K: [..., 3, 3]; cam_from_world: [..., 4, 4] or [..., 3, 4]
        -> uv [..., N, 2], z [..., N].
    """
    check_shapes(points_world=(points_world, "... N 3"), K=(K, "... 3 3"))
    check_rigid_shape(cam_from_world, field="cam_from_world")
    p_cam = _apply_rigid(cam_from_world, points_world)  # [..., N, 3]
    z = p_cam[..., 2]
    z_safe = torch.where(z.abs() < _MIN_ABS_Z, torch.full_like(z, _MIN_ABS_Z), z)
    x_n = p_cam[..., 0] / z_safe
    y_n = p_cam[..., 1] / z_safe
    k = K[..., None, :, :]  # [..., 1, 3, 3]
    u = k[..., 0, 0] * x_n + k[..., 0, 1] * y_n + k[..., 0, 2]
    v = k[..., 1, 1] * y_n + k[..., 1, 2]
    return torch.stack([u, v], dim=-1), z  # [..., N, 2], [..., N]


def camera_rays(
    K: torch.Tensor,
    world_from_cam: torch.Tensor,
    H: int,
    W: int,
    *,
    pixel_offset: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame rays through every pixel centre.

    Directions are *not* unit length: they are ``R_wc [x/z, y/z, 1]``, so their camera-frame z
    component is 1 and a point at ray parameter ``s`` has z-depth ``s``
    (``origin + depth * direction`` is the unprojected point).

    Args:
        K: Intrinsics in pixels.
        world_from_cam: Camera-to-world rigid transform (OpenCV camera frame).
        H: Image height in pixels.
        W: Image width in pixels.
        pixel_offset: See :func:`pixel_grid`.

    Returns:
        ``(origins, directions)`` in the world frame.

    Shapes:
        K: [..., 3, 3]; world_from_cam: [..., 4, 4] or [..., 3, 4]
        -> origins [..., H, W, 3], directions [..., H, W, 3].
    """
    check_shapes(K=(K, "... 3 3"))
    check_rigid_shape(world_from_cam, field="world_from_cam")
    dtype = torch.promote_types(K.dtype, world_from_cam.dtype)
    uv = pixel_grid(H, W, pixel_offset=pixel_offset, device=K.device, dtype=dtype)
    xy = _normalised_coords(uv, K)  # [..., H, W, 2]
    dirs_cam = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)  # [..., H, W, 3]
    R = world_from_cam[..., None, None, :3, :3]  # [..., 1, 1, 3, 3]
    directions = (R @ dirs_cam[..., None])[..., 0]  # [..., H, W, 3]
    origins = world_from_cam[..., None, None, :3, 3].expand_as(directions)  # [..., H, W, 3]
    return origins, directions


def reproject_depth(
    depth_src: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    *,
    pixel_offset: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each source pixel lands in a target camera, and at which target z-depth.

    Args:
        depth_src: Source z-depth map (invalid pixels are not masked; see :func:`unproject_depth`).
        K_src: Source intrinsics in pixels.
        cam_from_world_src: Source world-to-camera transform (OpenCV).
        K_tgt: Target intrinsics in pixels.
        cam_from_world_tgt: Target world-to-camera transform (OpenCV).
        pixel_offset: Pixel-centre convention of the source image (see :func:`pixel_grid`).
            ``uv_tgt`` is in the target ``K``'s pixel coordinates, so under the same convention
            the target pixel index is ``uv_tgt - pixel_offset``.

    Returns:
        ``(uv_tgt, z_tgt)`` per source pixel.

    Shapes:
        depth_src: [..., H, W]; K_src, K_tgt: [..., 3, 3]; cam_from_world_*: [..., 4, 4] or
        [..., 3, 4] -> uv_tgt [..., H, W, 2], z_tgt [..., H, W].
    """
    H, W = depth_src.shape[-2:]
    points = unproject_depth(
        depth_src, K_src, world_from_cam=invert_rigid(cam_from_world_src), pixel_offset=pixel_offset
    )  # [..., H, W, 3]
    flat = points.reshape(*points.shape[:-3], H * W, 3)  # [..., H*W, 3]
    uv, z = project_points(flat, K_tgt, cam_from_world_tgt)
    return uv.reshape(*uv.shape[:-2], H, W, 2), z.reshape(*z.shape[:-1], H, W)  # [..., H, W, 2], [..., H, W]
