"""Tests for z3d.geometry.cameras: validators, rigid algebra, 12-d pose, similarity fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from z3d.geometry import (
    as_homogeneous_cam_from_world,
    camera_centers,
    invert_rigid,
    pose_vector_12d,
    quat_to_mat,
    relative_pose,
    similarity_fit,
    to_homogeneous,
    validate_cam_from_world,
    validate_finite,
    validate_intrinsics,
    validate_rotation,
)

BATCH_SHAPES = [(), (2,), (2, 3)]


def random_rigid(shape: tuple[int, ...], *, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Random 4x4 rigid transforms with translations of a few units."""
    g = torch.Generator().manual_seed(seed)
    quat = torch.randn(*shape, 4, generator=g, dtype=dtype)
    t = 3 * torch.randn(*shape, 3, 1, generator=g, dtype=dtype)
    return to_homogeneous(torch.cat([quat_to_mat(quat), t], dim=-1))


def make_K(fx: float = 50.0, fy: float = 60.0, cx: float = 31.5, cy: float = 23.5) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


seeds = st.integers(min_value=0, max_value=2**31 - 1)


# ----------------------------------------------------------------------------- smoke / shapes


def test_smoke() -> None:
    T = random_rigid((), seed=0)
    validate_cam_from_world(T)
    validate_rotation(T[:3, :3])
    validate_intrinsics(make_K())
    assert torch.allclose(invert_rigid(T) @ T, torch.eye(4, dtype=T.dtype), atol=1e-12)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes(batch: tuple[int, ...], dtype: torch.dtype) -> None:
    T = random_rigid(batch, seed=1, dtype=dtype)
    assert invert_rigid(T).shape == (*batch, 4, 4)
    assert invert_rigid(T[..., :3, :]).shape == (*batch, 3, 4)
    assert to_homogeneous(T[..., :3, :]).shape == (*batch, 4, 4)
    assert relative_pose(T, T).shape == (*batch, 4, 4)
    assert camera_centers(T).shape == (*batch, 3)
    vec = pose_vector_12d(T, T, translation_scale=0.5)
    assert vec.shape == (*batch, 12) and vec.dtype == dtype
    assert as_homogeneous_cam_from_world(T[..., :3, :]).shape == (*batch, 4, 4)
    points = torch.randn(*batch, 5, 3, dtype=dtype)
    scale, R, t = similarity_fit(points, points)
    assert scale.shape == batch and R.shape == (*batch, 3, 3) and t.shape == (*batch, 3)


# ----------------------------------------------------------------------------- numerics


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=seeds)
def test_invert_rigid_involution(seed: int) -> None:
    T = random_rigid((3,), seed=seed)
    assert torch.allclose(invert_rigid(invert_rigid(T)), T, atol=1e-12)
    assert torch.allclose(invert_rigid(T), torch.linalg.inv(T), atol=1e-10)
    assert torch.allclose(T @ invert_rigid(T), torch.eye(4, dtype=T.dtype).expand(3, 4, 4), atol=1e-10)


def test_relative_pose_maps_source_points_to_target() -> None:
    T_tgt, T_src = random_rigid((), seed=2), random_rigid((), seed=3)
    p_world = torch.tensor([0.3, -1.0, 2.0, 1.0], dtype=torch.float64)
    p_src = T_src @ p_world
    assert torch.allclose(relative_pose(T_tgt, T_src) @ p_src, T_tgt @ p_world, atol=1e-10)


def test_pose_vector_12d_layout_and_scale() -> None:
    T_tgt, T_src0 = random_rigid((), seed=4), random_rigid((), seed=5)
    rel = T_tgt @ torch.linalg.inv(T_src0)
    vec = pose_vector_12d(T_tgt, T_src0, translation_scale=0.25)
    # Row-major: r11 r12 r13 t1 r21 ...
    assert torch.allclose(vec[0:3], rel[0, :3], atol=1e-10)
    assert torch.allclose(vec[[3, 7, 11]], 0.25 * rel[:3, 3], atol=1e-10)
    assert torch.allclose(vec[8:11], rel[2, :3], atol=1e-10)
    # Identity target == source 0.
    eye_vec = pose_vector_12d(T_src0, T_src0)
    assert torch.allclose(eye_vec, torch.eye(4, dtype=torch.float64)[:3].reshape(12), atol=1e-10)
    # A per-sample tensor scale broadcasts over the batch.
    scales = torch.tensor([1.0, 2.0], dtype=torch.float64)
    vecs = pose_vector_12d(T_tgt.expand(2, 4, 4), T_src0, translation_scale=scales)
    assert torch.allclose(vecs[1, [3, 7, 11]], 2.0 * vecs[0, [3, 7, 11]], atol=1e-10)
    assert torch.allclose(vecs[1, :3], vecs[0, :3])


def test_camera_centers_map_to_origin() -> None:
    T = random_rigid((4,), seed=6)
    c = camera_centers(T)
    c_h = torch.cat([c, torch.ones_like(c[..., :1])], dim=-1)  # [4, 4]
    assert torch.allclose((T @ c_h[..., None])[..., :3, 0], torch.zeros(4, 3, dtype=T.dtype), atol=1e-10)
    assert torch.allclose(c, invert_rigid(T)[..., :3, 3], atol=1e-12)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=seeds, scale=st.floats(min_value=0.05, max_value=20.0), num_points=st.integers(3, 12))
def test_similarity_fit_recovers_transform(seed: int, scale: float, num_points: int) -> None:
    T = random_rigid((), seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    src = torch.randn(num_points, 3, generator=g, dtype=torch.float64)
    dst = scale * src @ T[:3, :3].T + T[:3, 3]
    s_fit, R_fit, t_fit = similarity_fit(src, dst)
    validate_rotation(R_fit, field="R_fit")
    if torch.linalg.matrix_rank(src - src.mean(0)) < 3:
        return  # degenerate geometry: only the residual is meaningful
    assert math.isclose(float(s_fit), scale, rel_tol=1e-6)
    assert torch.allclose(R_fit, T[:3, :3], atol=1e-6)
    assert torch.allclose(t_fit, T[:3, 3], atol=1e-5 * max(1.0, scale))


def test_similarity_fit_two_points_and_reflection() -> None:
    src = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    dst = torch.tensor([[1.0, 1.0, 1.0], [1.0, 3.0, 1.0]], dtype=torch.float64)
    s, R, t = similarity_fit(src, dst)
    assert math.isclose(float(s), 2.0, rel_tol=1e-9)
    assert torch.allclose(s * src @ R.T + t, dst, atol=1e-9)
    # A mirrored point set has no exact proper fit; R must still be a rotation.
    g = torch.Generator().manual_seed(7)
    src = torch.randn(6, 3, generator=g, dtype=torch.float64)
    _, R, _ = similarity_fit(src, src * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    validate_rotation(R)


# ----------------------------------------------------------------------------- raises


def _scaled(T: torch.Tensor) -> torch.Tensor:
    T = T.clone()
    T[..., :3, :3] *= 1.1
    return T


def _reflected(T: torch.Tensor) -> torch.Tensor:
    T = T.clone()
    T[..., :3, 0] *= -1
    return T


def _sheared(T: torch.Tensor) -> torch.Tensor:
    T = T.clone()
    T[..., 0, 1] += 0.2
    return T


def _nan(T: torch.Tensor) -> torch.Tensor:
    T = T.clone()
    T[..., 1, 3] = float("nan")
    return T


def _bad_last_row(T: torch.Tensor) -> torch.Tensor:
    T = T.clone()
    T[..., 3, 0] = 0.5
    return T


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (_scaled, "orthonormal"),
        (_reflected, "determinant"),
        (_sheared, "orthonormal"),
        (_nan, "non-finite"),
        (_bad_last_row, "last row"),
    ],
)
def test_raises_cam_from_world(corrupt, message: str) -> None:
    T = random_rigid((2, 3), seed=8)
    bad = T.clone()
    bad[1, 2] = corrupt(T[1, 2])
    validate_cam_from_world(T, field="cam_from_world_src")
    with pytest.raises(ValueError, match=message) as info:
        validate_cam_from_world(bad, field="cam_from_world_src")
    assert "cam_from_world_src" in str(info.value)
    assert "(1, 2" in str(info.value)  # the offending batch index (then the entry for NaN)


@pytest.mark.parametrize("shape", [(4, 3), (3, 3), (2, 4), (4,)])
def test_raises_wrong_shape(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="world_from_cam"):
        validate_cam_from_world(torch.zeros(shape), field="world_from_cam")
    with pytest.raises(ValueError, match="R_gt"):
        validate_rotation(torch.zeros(shape), field="R_gt")
    with pytest.raises(ValueError, match="K_tgt"):
        validate_intrinsics(torch.zeros(shape), field="K_tgt")


def test_raises_dtype_and_type() -> None:
    with pytest.raises(ValueError, match="cam_from_world.*floating"):
        validate_cam_from_world(torch.eye(4, dtype=torch.int64))
    with pytest.raises(ValueError, match="K.*tensor"):
        validate_intrinsics([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])


def test_validators_accept_numpy() -> None:
    validate_cam_from_world(random_rigid((2,), seed=9).numpy())
    validate_intrinsics(make_K().numpy())
    with pytest.raises(ValueError, match="depth"):
        validate_finite(np.array([1.0, np.inf]), field="depth")


@pytest.mark.parametrize(
    ("entry", "value", "message"),
    [
        ((0, 0), 0.0, "fx"),
        ((1, 1), -3.0, "fy"),
        ((2, 0), 0.1, "lower triangle"),
        ((2, 2), 2.0, r"K\[2, 2\]"),
        ((0, 2), float("inf"), "non-finite"),
    ],
)
def test_raises_intrinsics(entry: tuple[int, int], value: float, message: str) -> None:
    K = make_K().expand(3, 3, 3).clone()
    K[2][entry] = value
    with pytest.raises(ValueError, match=message) as info:
        validate_intrinsics(K, field="K_src")
    assert "K_src" in str(info.value)
    if message != "non-finite":
        assert "(2,)" in str(info.value)


def test_validate_rotation_atol() -> None:
    R = torch.eye(3, dtype=torch.float64)
    R[0, 0] += 1e-4
    validate_rotation(R, atol=1e-3)
    with pytest.raises(ValueError, match="R_pred"):
        validate_rotation(R, field="R_pred", atol=1e-6)


def test_raises_similarity_fit() -> None:
    with pytest.raises(ValueError, match="points_dst"):
        similarity_fit(torch.zeros(4, 3), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="points_src"):
        similarity_fit(torch.zeros(1, 3), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="coincide"):
        similarity_fit(torch.ones(4, 3), torch.zeros(4, 3))


def test_raises_rank_too_low_names_field() -> None:
    from z3d.geometry import camera_centers, project_points

    with pytest.raises(ValueError, match="cam_from_world"):
        camera_centers(torch.zeros(4))
    with pytest.raises(ValueError, match="cam_from_world"):
        project_points(torch.zeros(2, 3), torch.eye(3), torch.zeros(4))


def test_similarity_fit_small_spread_float32() -> None:
    g = torch.Generator().manual_seed(10)
    src = 100.0 + 1e-2 * torch.randn(5, 3, generator=g)
    scale, R, _ = similarity_fit(src, 2.0 * src)
    assert torch.isfinite(R).all() and math.isclose(float(scale), 2.0, rel_tol=1e-2)


def test_pose_vector_12d_per_sample_scale_over_views() -> None:
    T_tgt = random_rigid((2, 3), seed=11)
    T_src0 = random_rigid((2, 1), seed=12)
    vec = pose_vector_12d(T_tgt, T_src0, translation_scale=torch.tensor([[1.0], [3.0]], dtype=torch.float64))
    ref = pose_vector_12d(T_tgt, T_src0)
    assert torch.allclose(vec[1][..., [3, 7, 11]], 3.0 * ref[1][..., [3, 7, 11]])
    assert torch.allclose(vec[0], ref[0])


def test_validate_finite_integer_input() -> None:
    validate_finite(torch.arange(3), field="idx")
    with pytest.raises(ValueError, match="points"):
        validate_finite(torch.tensor([[0.0, float("nan")]]), field="points")


def test_mirrored_camera_sees_the_mirrored_world_as_the_flipped_image() -> None:
    """F p through (mirror_intrinsics(K), mirror_cam_from_world(T)) lands at column W - 1 - u of p."""
    from z3d.geometry.cameras import mirror_cam_from_world, mirror_intrinsics, validate_cam_from_world

    gen = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(3, generator=gen, dtype=torch.float64), dim=0)
    angle = 0.7
    skew = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = torch.eye(3, dtype=torch.float64) + torch.sin(torch.tensor(angle)) * skew
    R = R + (1 - torch.cos(torch.tensor(angle))) * skew @ skew
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, torch.tensor([0.3, -0.2, 4.0], dtype=torch.float64)
    K = torch.tensor([[50.0, 0.5, 30.0], [0.0, 48.0, 22.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    W = 64
    points = torch.randn(20, 3, generator=gen, dtype=torch.float64)  # [N, 3], world

    def pixels(K, T, p):
        cam = p @ T[:3, :3].T + T[:3, 3]  # [N, 3]
        uvw = cam @ K.T
        return uvw[:, :2] / uvw[:, 2:]  # [N, 2]

    mirrored_T = mirror_cam_from_world(T)
    validate_cam_from_world(mirrored_T)  # still a proper rigid transform
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    uv, uv_m = pixels(K, T, points), pixels(mirror_intrinsics(K, W), mirrored_T, points * flip)
    torch.testing.assert_close(uv_m[:, 0], (W - 1) - uv[:, 0])
    torch.testing.assert_close(uv_m[:, 1], uv[:, 1])
    torch.testing.assert_close(mirror_cam_from_world(mirrored_T), T)  # an involution
    torch.testing.assert_close(mirror_intrinsics(mirror_intrinsics(K, W), W), K)
