"""Tests for z3d.geometry.projection: pixel grid, unprojection, projection, rays, reprojection."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from z3d.geometry import (
    camera_rays,
    invert_rigid,
    pixel_grid,
    project_points,
    quat_to_mat,
    reproject_depth,
    to_homogeneous,
    unproject_depth,
)

BATCH_SHAPES = [(), (2,), (2, 3)]
H, W = 6, 8


def random_rigid(shape: tuple[int, ...], *, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    quat = torch.randn(*shape, 4, generator=g, dtype=dtype)
    t = torch.randn(*shape, 3, 1, generator=g, dtype=dtype)
    return to_homogeneous(torch.cat([quat_to_mat(quat), t], dim=-1))


def make_K(
    shape: tuple[int, ...] = (), *, dtype: torch.dtype = torch.float64, skew: float = 0.0
) -> torch.Tensor:
    K = torch.tensor([[9.0, skew, (W - 1) / 2], [0.0, 7.0, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(*shape, 3, 3).clone()


def random_depth(shape: tuple[int, ...], *, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 1.0 + 4.0 * torch.rand(*shape, H, W, generator=g, dtype=dtype)


# ----------------------------------------------------------------------------- smoke / shapes


def test_smoke() -> None:
    depth = random_depth((), seed=0)
    points = unproject_depth(depth, make_K())
    uv, z = project_points(points.reshape(-1, 3), make_K(), torch.eye(4, dtype=torch.float64))
    assert torch.allclose(z, depth.reshape(-1))
    assert torch.allclose(uv.reshape(H, W, 2), pixel_grid(H, W, dtype=torch.float64), atol=1e-10)


def test_pixel_grid_convention() -> None:
    grid = pixel_grid(3, 4, pixel_offset=0.5, dtype=torch.float64)
    assert grid.shape == (3, 4, 2) and grid.dtype == torch.float64
    assert grid[2, 1].tolist() == [1.5, 2.5]  # (u, v) = (col, row) + offset
    assert pixel_grid(2, 2).dtype == torch.get_default_dtype()


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes(batch: tuple[int, ...], dtype: torch.dtype) -> None:
    depth = random_depth(batch, seed=1, dtype=dtype)
    K = make_K(batch, dtype=dtype)
    T = random_rigid(batch, seed=2, dtype=dtype)
    for world_from_cam in (None, T, T[..., :3, :]):
        points = unproject_depth(depth, K, world_from_cam=world_from_cam)
        assert points.shape == (*batch, H, W, 3) and points.dtype == dtype
    uv, z = project_points(points.reshape(*batch, H * W, 3), K, T)
    assert uv.shape == (*batch, H * W, 2) and z.shape == (*batch, H * W)
    origins, directions = camera_rays(K, T, H, W)
    assert origins.shape == directions.shape == (*batch, H, W, 3)
    uv, z = reproject_depth(depth, K, T, K, T)
    assert uv.shape == (*batch, H, W, 2) and z.shape == (*batch, H, W) and uv.dtype == dtype


def test_broadcast_shared_K() -> None:
    depth = random_depth((2, 3), seed=3)
    points = unproject_depth(depth, make_K())  # one K for all views
    assert points.shape == (2, 3, H, W, 3)
    assert torch.allclose(points[1, 2], unproject_depth(depth[1, 2], make_K()))


# ----------------------------------------------------------------------------- numerics


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), skew=st.floats(-2.0, 2.0), offset=st.sampled_from([0.0, 0.5]))
def test_project_unproject_roundtrip(seed: int, skew: float, offset: float) -> None:
    depth = random_depth((2,), seed=seed)
    K = make_K((2,), skew=skew)
    cam_from_world = random_rigid((2,), seed=seed + 1)
    points = unproject_depth(depth, K, world_from_cam=invert_rigid(cam_from_world), pixel_offset=offset)
    uv, z = project_points(points.reshape(2, H * W, 3), K, cam_from_world)
    grid = pixel_grid(H, W, pixel_offset=offset, dtype=torch.float64)
    assert torch.allclose(uv.reshape(2, H, W, 2), grid.expand(2, H, W, 2), atol=1e-8)
    assert torch.allclose(z.reshape(2, H, W), depth, atol=1e-10)


def test_unproject_matches_inverse_K() -> None:
    depth = random_depth((), seed=4)
    K = make_K(skew=0.7)
    grid = pixel_grid(H, W, dtype=torch.float64)
    homog = torch.cat([grid, torch.ones(H, W, 1, dtype=torch.float64)], dim=-1)  # [H, W, 3]
    expected = (torch.linalg.inv(K) @ homog[..., None])[..., 0] * depth[..., None]
    assert torch.allclose(unproject_depth(depth, K), expected, atol=1e-12)


def test_camera_rays_hit_unprojected_points() -> None:
    depth = random_depth((3,), seed=5)
    K = make_K((3,), skew=0.3)
    world_from_cam = invert_rigid(random_rigid((3,), seed=6))
    origins, directions = camera_rays(K, world_from_cam, H, W)
    points = unproject_depth(depth, K, world_from_cam=world_from_cam)
    assert torch.allclose(origins + depth[..., None] * directions, points, atol=1e-10)
    # Camera-frame z of every direction is exactly 1.
    dirs_cam = (world_from_cam[:, None, None, :3, :3].transpose(-1, -2) @ directions[..., None])[..., 0]
    assert torch.allclose(dirs_cam[..., 2], torch.ones(3, H, W, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(origins, world_from_cam[:, None, None, :3, 3].expand_as(origins))


def test_reproject_two_cameras_consistent() -> None:
    # A single known world point seen by two cameras.
    point = torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64)
    K_a, K_b = make_K(), make_K(skew=0.5) * torch.tensor([[1.2], [0.9], [1.0]], dtype=torch.float64)
    K_b[2, 2] = 1.0
    T_a = torch.eye(4, dtype=torch.float64)
    T_a[:3, 3] = torch.tensor([0.0, 0.0, 3.0])
    T_b = torch.eye(4, dtype=torch.float64)
    T_b[:3, :3] = quat_to_mat(torch.tensor([0.0, 0.1, 0.0, 1.0], dtype=torch.float64))
    T_b[:3, 3] = torch.tensor([0.5, 0.0, 2.5])
    uv_a, z_a = project_points(point[None], K_a, T_a)
    uv_b, z_b = project_points(point[None], K_b, T_b)
    # Build a depth map for camera A whose pixel (0, 0) is shifted so it sees the point exactly.
    K_a_shift = K_a.clone()
    K_a_shift[:2, 2] -= uv_a[0]
    depth = torch.full((H, W), float(z_a[0]), dtype=torch.float64)
    uv, z = reproject_depth(depth, K_a_shift, T_a, K_b, T_b)
    assert torch.allclose(uv[0, 0], uv_b[0], atol=1e-10)
    assert torch.allclose(z[0, 0], z_b[0], atol=1e-10)
    # Reprojecting into the same camera gives back the pixel grid and the depth.
    uv_self, z_self = reproject_depth(depth, K_a, T_a, K_a, T_a)
    assert torch.allclose(uv_self, pixel_grid(H, W, dtype=torch.float64), atol=1e-10)
    assert torch.allclose(z_self, depth, atol=1e-12)


def test_project_behind_camera_and_zero_depth() -> None:
    points = torch.tensor([[0.0, 0.0, -2.0], [1.0, 1.0, 0.0]], dtype=torch.float64)
    uv, z = project_points(points, make_K(), torch.eye(4, dtype=torch.float64))
    assert z.tolist() == [-2.0, 0.0]
    assert torch.isfinite(uv).all()


def test_gradcheck_unproject_and_project() -> None:
    depth = random_depth((), seed=7)[:3, :4].clone().requires_grad_(True)
    K = make_K(skew=0.2).requires_grad_(True)
    world_from_cam = random_rigid((), seed=8)[:3, :].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda d, k, t: unproject_depth(d, k, world_from_cam=t), (depth, K, world_from_cam)
    )
    points = (torch.randn(5, 3, dtype=torch.float64) + torch.tensor([0.0, 0.0, 4.0])).requires_grad_(True)
    cam_from_world = random_rigid((), seed=9)
    cam_from_world[:3, 3] = torch.tensor([0.0, 0.0, 8.0])  # keep the points in front of the camera
    cam_from_world.requires_grad_(True)
    assert torch.autograd.gradcheck(project_points, (points, K, cam_from_world))


# ----------------------------------------------------------------------------- raises


def test_raises_wrong_shapes() -> None:
    with pytest.raises(ValueError, match="K"):
        unproject_depth(torch.ones(H, W), torch.eye(4))
    with pytest.raises(ValueError, match="world_from_cam"):
        unproject_depth(torch.ones(H, W), torch.eye(3), world_from_cam=torch.eye(3))
    with pytest.raises(ValueError, match="points_world"):
        project_points(torch.ones(5, 2), torch.eye(3), torch.eye(4))
    with pytest.raises(ValueError, match="cam_from_world"):
        project_points(torch.ones(5, 3), torch.eye(3), torch.eye(3))
    with pytest.raises(ValueError, match="depth"):
        unproject_depth(torch.ones(W), torch.eye(3))
