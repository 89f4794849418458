"""Tests for z3d.geometry.pose_encoding: quaternions and VGGT's absT_quaR_FoV encoding."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from z3d.geometry import (
    extri_intri_to_pose_encoding,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    validate_rotation,
)

BATCH_SHAPES = [(), (2,), (2, 3)]
REFERENCE_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "reference"

unit_floats = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)
quats = st.tuples(unit_floats, unit_floats, unit_floats, unit_floats).filter(
    lambda q: sum(c * c for c in q) > 1e-2
)


def axis_angle_to_mat(axis: torch.Tensor, angle: float) -> torch.Tensor:
    """Rodrigues' formula, independent of the quaternion code under test."""
    k = axis / torch.linalg.vector_norm(axis)
    Kx = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=axis.dtype)
    return torch.eye(3, dtype=axis.dtype) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def same_up_to_sign(q1: torch.Tensor, q2: torch.Tensor, atol: float) -> bool:
    return bool(torch.allclose(q1, q2, atol=atol) or torch.allclose(q1, -q2, atol=atol))


# ----------------------------------------------------------------------------- smoke / shapes


def test_smoke() -> None:
    identity = torch.eye(3, dtype=torch.float64)
    assert mat_to_quat(identity).tolist() == [0.0, 0.0, 0.0, 1.0]
    assert torch.allclose(quat_to_mat(torch.tensor([0.0, 0.0, 0.0, 2.0], dtype=torch.float64)), identity)
    # 90 degrees about z (scalar last): x -> y.
    q = torch.tensor([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)], dtype=torch.float64)
    assert torch.allclose(quat_to_mat(q) @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
                          torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)  # fmt: skip


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes(batch: tuple[int, ...], dtype: torch.dtype) -> None:
    quat = torch.randn(*batch, 4, dtype=dtype)
    R = quat_to_mat(quat)
    assert R.shape == (*batch, 3, 3) and R.dtype == dtype
    assert mat_to_quat(R).shape == (*batch, 4)
    cam_from_world = torch.cat([R, torch.randn(*batch, 3, 1, dtype=dtype)], dim=-1)
    K = torch.tensor([[30.0, 0, 21], [0, 25.0, 14], [0, 0, 1]], dtype=dtype).expand(*batch, 3, 3)
    enc = extri_intri_to_pose_encoding(cam_from_world, K, (28, 42))
    assert enc.shape == (*batch, 9) and enc.dtype == dtype
    extr, intr = pose_encoding_to_extri_intri(enc, (28, 42))
    assert extr.shape == (*batch, 3, 4) and intr.shape == (*batch, 3, 3)


# ----------------------------------------------------------------------------- numerics


@settings(max_examples=60, deadline=None, derandomize=True)
@given(q=quats)
def test_quat_mat_quat_roundtrip(q: tuple[float, float, float, float]) -> None:
    quat = torch.tensor(q, dtype=torch.float64)
    R = quat_to_mat(quat)
    validate_rotation(R, atol=1e-10)
    back = mat_to_quat(R)
    assert back[3] >= 0
    assert math.isclose(float(torch.linalg.vector_norm(back)), 1.0, rel_tol=1e-12)
    assert same_up_to_sign(back, quat / torch.linalg.vector_norm(quat), atol=1e-9)
    # Scale invariance of quat_to_mat.
    assert torch.allclose(quat_to_mat(3.7 * quat), R, atol=1e-12)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    axis=st.tuples(unit_floats, unit_floats, unit_floats).filter(lambda a: sum(c * c for c in a) > 1e-2),
    angle=st.one_of(
        st.floats(min_value=0.0, max_value=math.pi),
        st.floats(min_value=math.pi - 1e-6, max_value=math.pi),  # near 180 degrees
        st.just(math.pi),
    ),
)
def test_mat_to_quat_all_rotations(axis: tuple[float, float, float], angle: float) -> None:
    R = axis_angle_to_mat(torch.tensor(axis, dtype=torch.float64), angle)
    quat = mat_to_quat(R)
    assert torch.isfinite(quat).all() and quat[3] >= 0
    assert torch.allclose(quat_to_mat(quat), R, atol=1e-9)
    # w = cos(angle / 2) under the w >= 0 standardisation.
    assert math.isclose(float(quat[3]), math.cos(angle / 2), abs_tol=1e-9)


def test_mat_to_quat_float32_batch_of_half_turns() -> None:
    axes = torch.eye(3, dtype=torch.float64)
    R = torch.stack([axis_angle_to_mat(a, math.pi) for a in axes]).float()  # [3, 3, 3]
    quat = mat_to_quat(R)
    assert torch.allclose(quat.abs(), torch.cat([axes, torch.zeros(3, 1, dtype=torch.float64)], 1).float())
    assert torch.allclose(quat_to_mat(quat), R, atol=1e-6)


def test_mat_to_quat_gradient_finite() -> None:
    for angle in (0.0, math.pi, 1.0):
        R = axis_angle_to_mat(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), angle).requires_grad_(True)
        mat_to_quat(R).sum().backward()
        assert torch.isfinite(R.grad).all()


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    q=quats,
    t=st.tuples(unit_floats, unit_floats, unit_floats),
    fx=st.floats(5.0, 500.0),
    fy=st.floats(5.0, 500.0),
    size=st.sampled_from([(56, 56), (28, 42), (518, 392)]),
)
def test_encode_decode_roundtrip(q, t, fx: float, fy: float, size: tuple[int, int]) -> None:
    H, W = size
    R = quat_to_mat(torch.tensor(q, dtype=torch.float64))
    cam_from_world = torch.cat([R, 5 * torch.tensor(t, dtype=torch.float64)[:, None]], dim=-1)  # [3, 4]
    K = torch.tensor([[fx, 0.0, W / 2], [0.0, fy, H / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    enc = extri_intri_to_pose_encoding(cam_from_world, K, (H, W))
    assert torch.allclose(enc[:3], cam_from_world[:, 3])
    extr, intr = pose_encoding_to_extri_intri(enc, (H, W))
    assert torch.allclose(extr, cam_from_world, atol=1e-9)
    assert torch.allclose(intr, K, rtol=1e-9)
    # 4x4 input encodes the same.
    homog = torch.cat([cam_from_world, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
    assert torch.allclose(extri_intri_to_pose_encoding(homog, K, (H, W)), enc)


def test_decode_vggt_principal_point_and_zero_fov() -> None:
    enc = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, math.pi / 2, 0.0], dtype=torch.float64)
    _, K = pose_encoding_to_extri_intri(enc, (28, 42))
    assert K[0, 2] == 21.0 and K[1, 2] == 14.0  # (W/2, H/2), VGGT's convention
    assert math.isclose(float(K[1, 1]), 14.0, rel_tol=1e-12)  # (H/2) / tan(45 deg)
    assert torch.isfinite(K).all()  # fov_w = 0 is clamped, not infinite


@pytest.mark.parametrize("name", ["vggt_tiny_reference", "vggt_tiny_reference_b"])
def test_decode_matches_official_reference(name: str) -> None:
    path = REFERENCE_DIR / f"{name}.safetensors"
    if not path.is_file():
        pytest.skip(f"shared reference file {path} is absent (needs /work/shared beside the repo)")
    from safetensors.torch import load_file

    ref = load_file(str(path))
    H, W = ref["input.images"].shape[-2:]
    extr, intr = pose_encoding_to_extri_intri(ref["output.pose_enc"], (H, W))
    for got, key in ((extr, "output.extrinsic"), (intr, "output.intrinsic")):
        expected = ref[key]
        atol = 1e-4 * max(1.0, float(expected.abs().max()))
        assert got.shape == expected.shape
        assert torch.allclose(got, expected, rtol=1e-4, atol=atol), key
    # Re-encoding the official decode recovers t, FoV and the rotation (quaternion up to scale/sign).
    enc = extri_intri_to_pose_encoding(extr, intr, (H, W))
    pose_enc = ref["output.pose_enc"]
    assert torch.allclose(enc[..., :3], pose_enc[..., :3])
    assert torch.allclose(enc[..., 7:], pose_enc[..., 7:], atol=1e-5)
    assert torch.allclose(quat_to_mat(enc[..., 3:7]), quat_to_mat(pose_enc[..., 3:7]), atol=1e-5)


# ----------------------------------------------------------------------------- raises


def test_raises_wrong_shapes() -> None:
    with pytest.raises(ValueError, match="quat"):
        quat_to_mat(torch.zeros(3))
    with pytest.raises(ValueError, match="R"):
        mat_to_quat(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="pose_enc"):
        pose_encoding_to_extri_intri(torch.zeros(2, 7), (28, 28))
    with pytest.raises(ValueError, match="K"):
        extri_intri_to_pose_encoding(torch.zeros(3, 4), torch.zeros(2, 2), (28, 28))
    with pytest.raises(ValueError, match="cam_from_world"):
        extri_intri_to_pose_encoding(torch.zeros(3, 3), torch.eye(3), (28, 28))
