"""Rigid camera transforms and their validation (pure torch functions).

Conventions (project-wide, OpenCV): camera x right, y down, z forward. ``cam_from_world`` is a
4x4 (or 3x4) rigid transform that maps world points to camera points, ``p_cam = R p_world + t``;
``world_from_cam`` is its inverse. ``K`` is the 3x3 pinhole intrinsic matrix in pixels.

Every function takes any number of leading batch dimensions (written ``...``) and keeps the
dtype and device of its inputs. Validators raise ``ValueError`` naming the field, the check that
failed and, for batched input, the first offending batch index.
"""

from __future__ import annotations

import numpy as np
import torch

from z3d.utils.shapes import check_shapes

__all__ = [
    "as_homogeneous_cam_from_world",
    "camera_centers",
    "check_rigid_shape",
    "invert_rigid",
    "mirror_cam_from_world",
    "mirror_intrinsics",
    "pose_vector_12d",
    "relative_pose",
    "similarity_fit",
    "to_homogeneous",
    "validate_cam_from_world",
    "validate_finite",
    "validate_intrinsics",
    "validate_rotation",
]


# --------------------------------------------------------------------------- validation helpers


def _as_float_tensor(x: torch.Tensor | np.ndarray, field: str) -> torch.Tensor:
    """Return ``x`` as a floating torch tensor, raising ``ValueError`` naming ``field`` otherwise."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{field}: expected a torch tensor or numpy array, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{field}: expected a floating dtype, got {x.dtype}")
    return x


def _check_trailing(x: torch.Tensor, trailing: tuple[int, ...], field: str) -> None:
    """Raise ``ValueError`` unless ``x.shape`` ends with ``trailing``."""
    n = len(trailing)
    if x.ndim < n or tuple(x.shape[-n:]) != trailing:
        spec = ",".join(str(s) for s in trailing)
        raise ValueError(f"{field}: expected shape [..., {spec}], got {tuple(x.shape)}")


def _where_first(bad: torch.Tensor) -> str:
    """Describe the first ``True`` entry of a batch mask ``bad`` (``''`` for unbatched input)."""
    if bad.ndim == 0:
        return ""
    idx = tuple(int(i) for i in torch.nonzero(bad)[0].tolist())
    return f" at batch index {idx}"


def check_rigid_shape(T: torch.Tensor, *, field: str = "cam_from_world") -> None:
    """Raise ``ValueError`` naming ``field`` unless ``T`` has shape ``[..., 4, 4]`` or ``[..., 3, 4]``.

    Shape only (always on, unlike ``check_shapes``); see :func:`validate_cam_from_world` for the
    full rigidity check.
    """
    if not hasattr(T, "shape") or len(T.shape) < 2 or T.shape[-1] != 4 or T.shape[-2] not in (3, 4):
        shape = tuple(T.shape) if hasattr(T, "shape") else type(T).__name__
        raise ValueError(f"{field}: expected shape [..., 4, 4] or [..., 3, 4], got {shape}")


def validate_finite(x: torch.Tensor | np.ndarray, *, field: str) -> None:
    """Raise if any entry of ``x`` is NaN or infinite.

    Args:
        x: Any tensor or array (integer input passes trivially).
        field: Name used in the error message.

    Raises:
        ValueError: naming ``field`` and the flat index of the first non-finite entry.

    Shapes:
        x: any.
    """
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{field}: expected a torch tensor or numpy array, got {type(x).__name__}")
    if not (x.is_floating_point() or x.is_complex()):
        return  # integer and bool values are always finite
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        flat_idx = int(torch.nonzero(~finite.reshape(-1))[0])
        idx = tuple(int(i) for i in np.unravel_index(flat_idx, tuple(x.shape))) if x.ndim else ()
        raise ValueError(f"{field}: non-finite value {x.reshape(-1)[flat_idx].item()} at index {idx}")


def validate_rotation(R: torch.Tensor | np.ndarray, *, field: str = "R", atol: float = 1e-5) -> None:
    """Raise unless ``R`` is a finite proper rotation (orthonormal, determinant +1).

    Args:
        R: Rotation matrices.
        field: Name used in the error message.
        atol: Tolerance on ``max |R^T R - I|`` and on ``|det R - 1|``.

    Raises:
        ValueError: naming ``field``, the failed check (shape, finite, orthonormal, det) and the
            first offending batch index.

    Shapes:
        R: [..., 3, 3].
    """
    R = _as_float_tensor(R, field)
    _check_trailing(R, (3, 3), field)
    validate_finite(R, field=field)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    ortho_err = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-2, -1))  # [...]
    bad = ortho_err > atol
    if bool(bad.any()):
        worst = float(ortho_err.max())
        raise ValueError(
            f"{field}: rotation is not orthonormal (max |R^T R - I| = {worst:.3g} > atol {atol:g})"
            f"{_where_first(bad)}"
        )
    det = torch.linalg.det(R)  # [...]
    bad = (det - 1.0).abs() > atol
    if bool(bad.any()):
        raise ValueError(
            f"{field}: rotation determinant must be +1 (a reflection has -1), got "
            f"{float(det[bad].reshape(-1)[0]):.6g}{_where_first(bad)}"
        )


def validate_cam_from_world(
    T: torch.Tensor | np.ndarray, *, field: str = "cam_from_world", atol: float = 1e-5
) -> torch.Tensor:
    """Raise unless ``T`` is a finite rigid transform; return it unchanged.

    A ``[..., 4, 4]`` matrix must have last row ``[0, 0, 0, 1]``; a ``[..., 3, 4]`` matrix is
    accepted too (see :func:`as_homogeneous_cam_from_world` to get the 4x4 form). The same checks
    apply to ``world_from_cam``; pass its name as ``field``.

    Args:
        T: Rigid transforms (OpenCV camera frame).
        field: Name used in the error message.
        atol: Tolerance of the rotation checks and of the last-row check.

    Returns:
        ``T`` as a torch tensor (numpy input is converted, not copied where possible).

    Raises:
        ValueError: naming ``field``, the failed check and the first offending batch index.

    Shapes:
        T: [..., 4, 4] or [..., 3, 4].
    """
    T = _as_float_tensor(T, field)
    check_rigid_shape(T, field=field)
    validate_finite(T, field=field)
    if T.shape[-2] == 4:
        last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
        row_err = (T[..., 3, :] - last).abs().amax(dim=-1)  # [...]
        bad = row_err > atol
        if bool(bad.any()):
            raise ValueError(f"{field}: last row must be [0, 0, 0, 1]{_where_first(bad)}")
    validate_rotation(T[..., :3, :3], field=f"{field} rotation", atol=atol)
    return T


def as_homogeneous_cam_from_world(
    T: torch.Tensor | np.ndarray, *, field: str = "cam_from_world", atol: float = 1e-5
) -> torch.Tensor:
    """Validate a rigid transform and return its 4x4 form.

    Shapes:
        T: [..., 4, 4] or [..., 3, 4] -> [..., 4, 4].
    """
    return to_homogeneous(validate_cam_from_world(T, field=field, atol=atol))


def validate_intrinsics(K: torch.Tensor | np.ndarray, *, field: str = "K", atol: float = 1e-6) -> None:
    """Raise unless ``K`` is a finite pinhole intrinsic matrix in pixels.

    Checks: finite, ``fx > 0`` and ``fy > 0``, zero lower triangle, ``K[2, 2] == 1`` (skew
    ``K[0, 1]`` may be non-zero).

    Args:
        K: Intrinsic matrices.
        field: Name used in the error message.
        atol: Tolerance of the lower-triangle and ``K[2, 2]`` checks.

    Raises:
        ValueError: naming ``field``, the failed check and the first offending batch index.

    Shapes:
        K: [..., 3, 3].
    """
    K = _as_float_tensor(K, field)
    _check_trailing(K, (3, 3), field)
    validate_finite(K, field=field)
    for name, (r, c) in (("fx", (0, 0)), ("fy", (1, 1))):
        bad = K[..., r, c] <= 0
        if bool(bad.any()):
            raise ValueError(
                f"{field}: focal length {name} must be > 0, got {float(K[..., r, c][bad].reshape(-1)[0]):.6g}"
                f"{_where_first(bad)}"
            )
    lower = torch.stack([K[..., 1, 0], K[..., 2, 0], K[..., 2, 1]], dim=-1)  # [..., 3]
    bad = lower.abs().amax(dim=-1) > atol
    if bool(bad.any()):
        raise ValueError(f"{field}: lower triangle (K[1,0], K[2,0], K[2,1]) must be zero{_where_first(bad)}")
    bad = (K[..., 2, 2] - 1.0).abs() > atol
    if bool(bad.any()):
        raise ValueError(f"{field}: K[2, 2] must be 1{_where_first(bad)}")


# --------------------------------------------------------------------------- rigid algebra


def to_homogeneous(T: torch.Tensor) -> torch.Tensor:
    """Append the row ``[0, 0, 0, 1]`` to a 3x4 transform (4x4 input is returned as is).

    Shapes:
        T: [..., 3, 4] or [..., 4, 4] -> [..., 4, 4].
    """
    check_rigid_shape(T, field="T")
    if T.shape[-2] == 4:
        return T
    last = torch.zeros(*T.shape[:-2], 1, 4, dtype=T.dtype, device=T.device)
    last[..., 0, 3] = 1.0
    return torch.cat([T, last], dim=-2)  # [..., 4, 4]


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    """Invert a rigid transform in closed form: ``[R | t]^-1 = [R^T | -R^T t]``.

    Turns ``cam_from_world`` into ``world_from_cam`` and back. The input is assumed rigid (see
    :func:`validate_cam_from_world`); no general matrix inverse is taken.

    Args:
        T: Rigid transforms.

    Returns:
        The inverse, with the same shape as ``T`` (3x4 in, 3x4 out; 4x4 in, 4x4 out).

    Shapes:
        T: [..., 4, 4] or [..., 3, 4] -> same.
    """
    check_rigid_shape(T, field="T")
    R_inv = T[..., :3, :3].transpose(-1, -2)  # [..., 3, 3]
    t_inv = -(R_inv @ T[..., :3, 3:4])  # [..., 3, 1]
    out = torch.cat([R_inv, t_inv], dim=-1)  # [..., 3, 4]
    return to_homogeneous(out) if T.shape[-2] == 4 else out


def mirror_cam_from_world(T: torch.Tensor) -> torch.Tensor:
    """The pose of a camera in the world mirrored across its x = 0 plane, image x flipped.

    With ``F = diag(-1, 1, 1)`` on both sides (``F R F``, ``F t``), a world point ``F p`` seen by
    the mirrored camera lands at the mirrored pixel of ``p``: the view of the mirrored world is the
    horizontally flipped image (with :func:`mirror_intrinsics`). ``F R F`` is a proper rotation,
    and relative poses mirror alike, so a pose in source 0's frame stays in it.

    Shapes:
        T: [..., 4, 4] or [..., 3, 4] -> same.
    """
    check_rigid_shape(T, field="T")
    sign = torch.tensor([-1.0, 1.0, 1.0], dtype=T.dtype, device=T.device)
    out = T.clone()
    out[..., :3, :3] = T[..., :3, :3] * sign[:, None] * sign[None, :]  # F R F
    out[..., :3, 3] = T[..., :3, 3] * sign  # F t
    return out


def mirror_intrinsics(K: torch.Tensor, width: int) -> torch.Tensor:
    """``K`` of the horizontally flipped image of ``width`` pixels (integer pixel centres).

    Column ``u`` becomes ``width - 1 - u``; with :func:`mirror_cam_from_world` the focal length
    keeps its sign and the principal point moves to ``width - 1 - cx`` (skew flips its sign).

    Shapes:
        K: [..., 3, 3] -> [..., 3, 3].
    """
    out = K.clone()
    out[..., 0, 2] = (width - 1) - K[..., 0, 2]
    out[..., 0, 1] = -K[..., 0, 1]
    return out


def relative_pose(cam_from_world_tgt: torch.Tensor, cam_from_world_src: torch.Tensor) -> torch.Tensor:
    """Return ``tgt_from_src = cam_from_world_tgt @ world_from_cam_src``.

    It maps points in the source camera frame to the target camera frame.

    Shapes:
        cam_from_world_tgt: [..., 4, 4] or [..., 3, 4]; cam_from_world_src: same; -> [..., 4, 4]
        (leading dimensions broadcast).
    """
    return to_homogeneous(cam_from_world_tgt) @ invert_rigid(to_homogeneous(cam_from_world_src))


def pose_vector_12d(
    cam_from_world_tgt: torch.Tensor,
    cam_from_world_src0: torch.Tensor,
    *,
    translation_scale: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """The 12-d target pose the denoiser is conditioned on (DECISIONS.md §4 and §5).

    The first three rows of ``cam_from_world[target] @ world_from_cam[source0]`` flattened
    row-major, ``[r11, r12, r13, t1, r21, r22, r23, t2, r31, r32, r33, t3]``, with the three
    translations multiplied by ``translation_scale``. §5 divides translations by the median valid
    depth of source 0, so the caller passes ``1 / median_depth``.

    Args:
        cam_from_world_tgt: Target camera poses (OpenCV).
        cam_from_world_src0: Source-0 camera poses (OpenCV); broadcasts against the targets.
        translation_scale: A float, or a tensor that broadcasts (right-aligned, as usual) against
            the leading dimensions, e.g. ``[B, 1]`` for ``[B, S]`` poses.

    Returns:
        The 12-d pose vectors.

    Shapes:
        cam_from_world_tgt: [..., 4, 4] or [..., 3, 4]; cam_from_world_src0: same; -> [..., 12].
    """
    tgt_from_src0 = relative_pose(cam_from_world_tgt, cam_from_world_src0)[..., :3, :]  # [..., 3, 4]
    scale = torch.as_tensor(translation_scale, dtype=tgt_from_src0.dtype, device=tgt_from_src0.device)
    t = tgt_from_src0[..., 3:4] * scale[..., None, None]  # [..., 3, 1]
    out = torch.cat([tgt_from_src0[..., :3].expand(*t.shape[:-1], 3), t], dim=-1)  # [..., 3, 4]
    return out.reshape(*out.shape[:-2], 12)  # [..., 12]


def camera_centers(cam_from_world: torch.Tensor) -> torch.Tensor:
    """World-frame camera centres, ``c = -R^T t``.

    Shapes:
        cam_from_world: [..., 4, 4] or [..., 3, 4] -> [..., 3].
    """
    check_rigid_shape(cam_from_world, field="cam_from_world")
    R = cam_from_world[..., :3, :3]
    t = cam_from_world[..., :3, 3:4]
    return -(R.transpose(-1, -2) @ t)[..., 0]  # [..., 3]


def similarity_fit(
    points_src: torch.Tensor, points_dst: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares similarity ``dst ≈ scale * R @ src + t`` (Umeyama, 1991).

    Used to align posed source camera centres with a 3D foundation model's predicted ones
    (DECISIONS.md §5). ``R`` is always a proper rotation (the reflection case is corrected).
    With two points the rotation about their common line is undetermined; any valid one is
    returned.

    Args:
        points_src: Source points.
        points_dst: Corresponding destination points.

    Returns:
        ``(scale, R, t)``.

    Raises:
        ValueError: on mismatched shapes, fewer than 2 points, or coincident source points.

    Shapes:
        points_src: [..., N, 3]; points_dst: [..., N, 3] -> scale [...], R [..., 3, 3], t [..., 3].
    """
    check_shapes(points_src=(points_src, "... N 3"), points_dst=(points_dst, "... N 3"))
    n = points_src.shape[-2]
    if n < 2:
        raise ValueError(f"points_src: need at least 2 points for a similarity fit, got N={n}")
    mu_src = points_src.mean(dim=-2, keepdim=True)  # [..., 1, 3]
    mu_dst = points_dst.mean(dim=-2, keepdim=True)  # [..., 1, 3]
    x = points_src - mu_src  # [..., N, 3]
    y = points_dst - mu_dst  # [..., N, 3]
    var_src = (x * x).sum(dim=(-2, -1)) / n  # [...]
    # Coincident points leave only rounding noise ~ (eps |mu|)^2 in the variance.
    finfo = torch.finfo(var_src.dtype)
    noise = (10 * finfo.eps) ** 2 * (mu_src * mu_src).sum(dim=(-2, -1)) + finfo.tiny
    if bool((var_src <= noise).any()):
        raise ValueError("points_src: source points coincide; the similarity fit is undefined")
    cov = y.transpose(-1, -2) @ x / n  # [..., 3, 3] (dst x src)
    U, sigma, Vh = torch.linalg.svd(cov)
    # Flip the last singular direction when U V^T would be a reflection.
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    signs = torch.ones_like(sigma)
    signs = torch.cat([signs[..., :2], d[..., None]], dim=-1)  # [..., 3]
    R = U @ torch.diag_embed(signs) @ Vh  # [..., 3, 3]
    scale = (sigma * signs).sum(dim=-1) / var_src  # [...]
    t = mu_dst[..., 0, :] - scale[..., None] * (R @ mu_src[..., 0, :, None])[..., 0]  # [..., 3]
    return scale, R, t
