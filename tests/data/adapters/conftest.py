"""Shared pieces of the adapter tests: an analytic ground-truth scene and the checks.

The ground truth is the inside of an axis-aligned box room seen by a few cameras near its
centre (OpenCV cameras, world in metres), so every pixel has a known z-depth. Each dataset's
test writes this scene in the dataset's native layout, converts it, reads it back with
``read_scene`` and checks (a) depth, K and poses against the ground truth and (b) that a point
unprojected from one view and projected into another lands on the 3D point that the other
view's depth gives there.

Tests get these helpers through the ``gt`` and ``checks`` fixtures (no imports between test
files are needed).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from z3d.geometry.cameras import invert_rigid
from z3d.geometry.projection import camera_rays, project_points, unproject_depth

ROOM_MIN = np.array([-2.0, -1.5, -1.0])  # metres, OpenCV-style world (y down)
ROOM_MAX = np.array([2.0, 1.2, 3.5])
# (position, yaw, pitch, roll) per camera; yaw about world y, pitch about x, roll about z (radians).
CAMERAS = (
    ((0.0, 0.0, 0.0), 0.0, 0.0, 0.0),
    ((0.3, -0.1, 0.2), -0.25, 0.08, 0.05),
    ((-0.25, 0.15, -0.1), 0.2, -0.1, -0.06),
)


@dataclass(frozen=True, kw_only=True)
class GroundTruth:
    """Known views of the box room.

    Shapes:
        K [N, 3, 3], cam_from_world [N, 4, 4] (OpenCV, metres), depth [N, H, W] float64 metres,
        images [N, H, W, 3] uint8.
    """

    K: np.ndarray
    cam_from_world: np.ndarray
    depth: np.ndarray
    images: np.ndarray

    @property
    def world_from_cam(self) -> np.ndarray:
        return invert_rigid(torch.from_numpy(self.cam_from_world)).numpy()


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = (
        np.cos(yaw),
        np.sin(yaw),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(roll),
        np.sin(roll),
    )
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def render_box(
    K: np.ndarray, world_from_cam: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth and a checker texture of the room interior for one camera.

    Shapes:
        K [3, 3], world_from_cam [4, 4] -> depth [H, W] float64, rgb [H, W, 3] uint8.
    """
    origins, dirs = camera_rays(torch.from_numpy(K), torch.from_numpy(world_from_cam), height, width)
    o, d = origins.numpy(), dirs.numpy()  # [H, W, 3]; camera-frame z of d is 1, so t = z-depth
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axes = np.where(d > 0, (ROOM_MAX - o) / d, np.where(d < 0, (ROOM_MIN - o) / d, np.inf))
    depth = t_axes.min(axis=-1)  # [H, W]
    face = t_axes.argmin(axis=-1)  # [H, W] which wall pair was hit
    points = o + depth[..., None] * d  # [H, W, 3]
    checker = (np.floor(points * 2.0).sum(axis=-1) % 2).astype(np.float64)  # [H, W]
    rgb = np.stack(
        [60 + 120 * checker + 30 * (face == 0), 60 + 60 * (face == 1) + 80 * checker, 90 + 70 * (face == 2)],
        -1,
    )
    return depth, np.clip(rgb, 0, 255).astype(np.uint8)


def make_ground_truth(K: np.ndarray, height: int, width: int, *, num_views: int = 3) -> GroundTruth:
    """The box room seen by the first ``num_views`` cameras of ``CAMERAS`` with intrinsics ``K``."""
    Ks, poses, depths, images = [], [], [], []
    for position, yaw, pitch, roll in CAMERAS[:num_views]:
        world_from_cam = np.eye(4)
        world_from_cam[:3, :3] = _rotation(yaw, pitch, roll)
        world_from_cam[:3, 3] = position
        depth, rgb = render_box(K, world_from_cam, height, width)
        Ks.append(K.copy())
        poses.append(invert_rigid(torch.from_numpy(world_from_cam)).numpy())
        depths.append(depth)
        images.append(rgb)
    return GroundTruth(
        K=np.stack(Ks), cam_from_world=np.stack(poses), depth=np.stack(depths), images=np.stack(images)
    )


def pinhole(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def assert_matches_ground_truth(
    scene,
    gt: GroundTruth,
    *,
    depth_scale: float = 1.0,
    depth_rtol: float = 1e-3,
    image_mean_atol: float = 0.0,
    expected_valid: np.ndarray | None = None,
    translation_scale: float = 1.0,
) -> None:
    """(a) Converted cameras, depth (in ``depth_scale`` x metres) and RGB equal the ground truth.

    RGB must match exactly unless ``image_mean_atol`` allows for lossy (JPEG) storage.
    """
    assert scene.num_views == gt.K.shape[0]
    np.testing.assert_allclose(scene.K, gt.K, atol=1e-6)
    np.testing.assert_allclose(scene.cam_from_world[:, :3, :3], gt.cam_from_world[:, :3, :3], atol=1e-6)
    np.testing.assert_allclose(
        scene.cam_from_world[:, :3, 3],
        gt.cam_from_world[:, :3, 3] * translation_scale,
        atol=1e-6 * translation_scale,
    )
    valid = np.asarray(scene.valid)
    if expected_valid is not None:
        np.testing.assert_array_equal(valid, expected_valid)
    assert valid.mean() > 0.5
    depth = np.asarray(scene.depth)
    np.testing.assert_allclose(depth[valid], gt.depth[valid] * depth_scale, rtol=depth_rtol)
    assert (depth[~valid] == 0).all()
    diff = np.abs(np.asarray(scene.images).astype(int) - gt.images.astype(int))
    assert diff.mean() <= image_mean_atol, f"RGB differs by {diff.mean():.2f} on average"


def _bilinear_valid(depth: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear depth at ``uv`` and whether all four neighbours are valid and inside.

    Shapes:
        depth [H, W], uv [N, 2] -> [N], [N].
    """
    H, W = depth.shape
    u0, v0 = torch.floor(uv[:, 0]), torch.floor(uv[:, 1])
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 <= W - 1) & (v0 + 1 <= H - 1)
    u0c, v0c = u0.clamp(0, W - 2).long(), v0.clamp(0, H - 2).long()
    du, dv = uv[:, 0] - u0, uv[:, 1] - v0
    d00, d01 = depth[v0c, u0c], depth[v0c, u0c + 1]
    d10, d11 = depth[v0c + 1, u0c], depth[v0c + 1, u0c + 1]
    ok = inside & (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    value = (1 - dv) * ((1 - du) * d00 + du * d01) + dv * ((1 - du) * d10 + du * d11)
    return value, ok


def assert_reprojection_consistent(
    scene, *, rel_tol: float = 0.01, min_covisible: float = 0.3, min_agree: float = 0.95
) -> None:
    """(b) For each ordered pair of views, unprojected points of A land on B's surface.

    A valid pixel of A is unprojected with its depth; projected into B it must be in front of
    B and inside; B's (bilinear) depth there, unprojected at that sub-pixel position, must give
    the same world point within ``rel_tol`` of the depth on ``min_agree`` of those pixels, and
    at least ``min_covisible`` of A's valid pixels must be seen by B (a wrong pose convention
    sends them behind the camera).
    """
    depth = torch.from_numpy(np.asarray(scene.depth, dtype=np.float64))
    K = torch.from_numpy(np.asarray(scene.K))
    cam_from_world = torch.from_numpy(np.asarray(scene.cam_from_world))
    world_from_cam = invert_rigid(cam_from_world)
    N, H, W = depth.shape
    assert N >= 2
    stride = max(1, (H * W) // 20000)
    for a in range(N):
        b = (a + 1) % N
        points = unproject_depth(depth[a], K[a], world_from_cam=world_from_cam[a])  # [H, W, 3]
        valid_a = depth[a] > 0
        pts = points[valid_a][::stride]  # [P, 3], thinned so large fixtures stay fast
        uv, z = project_points(pts, K[b], cam_from_world[b])
        d_b, ok = _bilinear_valid(depth[b], uv)
        ok &= z > 0
        covisible = ok.double().mean().item()
        assert covisible >= min_covisible, f"views {a}->{b}: only {covisible:.1%} of points seen"
        ray_b = (
            torch.cat([uv[ok], torch.ones_like(uv[ok][:, :1])], dim=-1) @ torch.linalg.inv(K[b]).T
        )  # [Q, 3]
        q_cam = ray_b * d_b[ok][:, None]  # [Q, 3]
        q_world = q_cam @ world_from_cam[b, :3, :3].T + world_from_cam[b, :3, 3]
        err = (q_world - pts[ok]).norm(dim=-1) / z[ok]
        agree = (err < rel_tol).double().mean().item()
        assert agree >= min_agree, f"views {a}->{b}: only {agree:.1%} of covisible points agree"


@pytest.fixture(scope="session")
def checks() -> SimpleNamespace:
    """The helpers of this module, for the test files."""
    return SimpleNamespace(
        make_ground_truth=make_ground_truth,
        render_box=render_box,
        pinhole=pinhole,
        matches_ground_truth=assert_matches_ground_truth,
        reprojection_consistent=assert_reprojection_consistent,
    )
