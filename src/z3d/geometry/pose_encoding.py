"""VGGT's 9-d camera encoding ``absT_quaR_FoV`` and quaternion helpers (spec: VGGT.md §6).

Layout of the 9 numbers: ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]``: the translation
and rotation of ``cam_from_world`` (OpenCV, world-to-camera) with the quaternion **scalar last**,
then the vertical and horizontal field of view in radians.

Intrinsics convention: VGGT puts the principal point at ``(W/2, H/2)``, not at the centred
``((W-1)/2, (H-1)/2)`` of our integer-pixel-centre convention (``projection`` module). The
encoding stores no principal point: decoding always returns ``(W/2, H/2)`` and encoding ignores
``K``'s ``cx, cy``. Convert explicitly when mixing VGGT cameras with ours.
"""

from __future__ import annotations

import torch

from z3d.geometry.cameras import check_rigid_shape
from z3d.utils.shapes import check_shapes

__all__ = [
    "extri_intri_to_pose_encoding",
    "focal_to_fov",
    "fov_to_focal",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "quat_to_mat",
]

# A FoV of 0 (VGGT's FoV activation is a ReLU) would give an infinite focal length.
_MIN_FOV = 1e-6


def quat_to_mat(quat: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a quaternion ``(x, y, z, w)`` (scalar last).

    The quaternion need not be unit: the ``2 / |q|^2`` form makes the result scale invariant
    (VGGT's camera head does not normalise it).

    Shapes:
        quat: [..., 4] -> [..., 3, 3].
    """
    check_shapes(quat=(quat, "... 4"))
    x, y, z, w = torch.unbind(quat, dim=-1)
    two_s = 2.0 / (quat * quat).sum(dim=-1)
    mat = torch.stack(
        [
            1 - two_s * (y * y + z * z),
            two_s * (x * y - z * w),
            two_s * (x * z + y * w),
            two_s * (x * y + z * w),
            1 - two_s * (x * x + z * z),
            two_s * (y * z - x * w),
            two_s * (x * z - y * w),
            two_s * (y * z + x * w),
            1 - two_s * (x * x + y * y),
        ],
        dim=-1,
    )  # [..., 9]
    return mat.reshape(*quat.shape[:-1], 3, 3)  # [..., 3, 3]


def _sqrt_positive(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(x, 0))`` with a zero (not infinite) gradient where ``x <= 0``."""
    positive = x > 0
    safe = torch.where(positive, x, torch.ones_like(x))
    return torch.where(positive, torch.sqrt(safe), torch.zeros_like(x))


def mat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternion ``(x, y, z, w)`` (scalar last) of a rotation matrix, standardised to ``w >= 0``.

    Robust for every rotation, including 180°: for a unit quaternion ``4w^2 = 1 + tr R`` and
    ``4x^2 = 1 + R00 - R11 - R22`` (likewise y, z), and each component paired with one of these
    squares can be read off the off-diagonal sums and differences. Four candidate quaternions
    are built, one divided by each ``4 |component|``, and the one with the largest divisor is
    kept, so it never divides by a small number (the largest squared component is >= 1/4).

    Shapes:
        R: [..., 3, 3] -> [..., 4].
    """
    check_shapes(R=(R, "... 3 3"))
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = torch.unbind(R.reshape(*R.shape[:-2], 9), dim=-1)
    # 2|w|, 2|x|, 2|y|, 2|z| from the diagonal.
    two_abs = _sqrt_positive(
        torch.stack(
            [
                1 + m00 + m11 + m22,
                1 + m00 - m11 - m22,
                1 - m00 + m11 - m22,
                1 - m00 - m11 + m22,
            ],
            dim=-1,
        )
    )  # [..., 4] in (w, x, y, z) order
    aw, ax, ay, az = torch.unbind(two_abs, dim=-1)
    # Row k = 4 * q_k * (w, x, y, z); each row is in (x, y, z, w) order.
    candidates = torch.stack(
        [
            torch.stack([m21 - m12, m02 - m20, m10 - m01, aw * aw], dim=-1),
            torch.stack([ax * ax, m10 + m01, m02 + m20, m21 - m12], dim=-1),
            torch.stack([m10 + m01, ay * ay, m12 + m21, m02 - m20], dim=-1),
            torch.stack([m02 + m20, m12 + m21, az * az, m10 - m01], dim=-1),
        ],
        dim=-2,
    )  # [..., 4, 4]
    # Floor the divisor so the discarded candidates stay finite (and so do their gradients).
    candidates = candidates / (2.0 * two_abs[..., None].clamp_min(0.1))  # [..., 4, 4]
    best = two_abs.argmax(dim=-1)  # [...]
    index = best[..., None, None].expand(*best.shape, 1, 4)  # [..., 1, 4]
    quat = torch.gather(candidates, -2, index)[..., 0, :]  # [..., 4]
    quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    return torch.where(quat[..., 3:4] < 0, -quat, quat)


def extri_intri_to_pose_encoding(
    cam_from_world: torch.Tensor, K: torch.Tensor, image_size_hw: tuple[int, int]
) -> torch.Tensor:
    """Encode cameras as VGGT's 9-d ``absT_quaR_FoV`` vectors.

    ``fov_h = 2 atan((H/2) / fy)`` and ``fov_w = 2 atan((W/2) / fx)``; the principal point and
    skew of ``K`` are not encoded (VGGT assumes ``(W/2, H/2)`` and no skew).

    Args:
        cam_from_world: World-to-camera rigid transforms (OpenCV).
        K: Intrinsics in pixels.
        image_size_hw: ``(H, W)`` in pixels.

    Returns:
        ``[t(3), quat xyzw (4), fov_h, fov_w]`` per camera.

    Shapes:
        cam_from_world: [..., 3, 4] or [..., 4, 4]; K: [..., 3, 3] -> [..., 9].
    """
    check_rigid_shape(cam_from_world, field="cam_from_world")
    check_shapes(K=(K, "... 3 3"))
    H, W = image_size_hw
    t = cam_from_world[..., :3, 3]  # [..., 3]
    quat = mat_to_quat(cam_from_world[..., :3, :3])  # [..., 4]
    fov_h = focal_to_fov(K[..., 1, 1], H)[..., None]  # [..., 1]
    fov_w = focal_to_fov(K[..., 0, 0], W)[..., None]  # [..., 1]
    lead = torch.broadcast_shapes(t.shape[:-1], fov_h.shape[:-1])
    parts = [t, quat, fov_h, fov_w]
    return torch.cat([p.expand(*lead, p.shape[-1]) for p in parts], dim=-1)  # [..., 9]


def pose_encoding_to_extri_intri(
    pose_enc: torch.Tensor, image_size_hw: tuple[int, int], *, min_fov: float = _MIN_FOV
) -> tuple[torch.Tensor, torch.Tensor]:
    """Decode VGGT's 9-d ``absT_quaR_FoV`` vectors into ``cam_from_world`` and ``K``.

    ``R = quat_to_mat(q)`` (any non-zero quaternion scale), ``fx = (W/2) / tan(fov_w/2)``,
    ``fy = (H/2) / tan(fov_h/2)``, principal point ``(W/2, H/2)``: VGGT's convention, which is
    half a pixel off our centred ``((W-1)/2, (H-1)/2)``.

    Args:
        pose_enc: Encoded cameras ``[t(3), quat xyzw (4), fov_h, fov_w]``.
        image_size_hw: ``(H, W)`` in pixels.
        min_fov: FoVs are clamped to at least this (radians) so a zero FoV stays finite.

    Returns:
        ``(cam_from_world, K)``: world-to-camera ``[R | t]`` (OpenCV) and intrinsics in pixels.

    Shapes:
        pose_enc: [..., 9] -> cam_from_world [..., 3, 4], K [..., 3, 3].
    """
    check_shapes(pose_enc=(pose_enc, "... 9"))
    H, W = image_size_hw
    t = pose_enc[..., :3]
    R = quat_to_mat(pose_enc[..., 3:7])  # [..., 3, 3]
    cam_from_world = torch.cat([R, t[..., None]], dim=-1)  # [..., 3, 4]
    fov_h = pose_enc[..., 7].clamp_min(min_fov)
    fov_w = pose_enc[..., 8].clamp_min(min_fov)
    fy = fov_to_focal(fov_h, H)
    fx = fov_to_focal(fov_w, W)
    zeros = torch.zeros_like(fx)
    ones = torch.ones_like(fx)
    K = torch.stack(
        [fx, zeros, zeros + W / 2.0, zeros, fy, zeros + H / 2.0, zeros, zeros, ones], dim=-1
    )  # [..., 9]
    return cam_from_world, K.reshape(*pose_enc.shape[:-1], 3, 3)  # [..., 3, 4], [..., 3, 3]


def fov_to_focal(fov: torch.Tensor, size_px: float) -> torch.Tensor:
    """Focal length in pixels for a field of view (radians) across ``size_px`` pixels."""
    return (size_px / 2.0) / torch.tan(fov / 2.0)


def focal_to_fov(focal: torch.Tensor, size_px: float) -> torch.Tensor:
    """Field of view (radians) across ``size_px`` pixels for a focal length in pixels."""
    return 2.0 * torch.atan((size_px / 2.0) / focal)
