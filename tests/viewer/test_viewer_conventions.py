"""z3d's OpenCV cam_from_world <-> viser node poses, checked against viser's own transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from z3d.geometry.pose_encoding import quat_to_mat
from z3d.viewer.conventions import (
    K_from_vertical_fov,
    cam_from_world_from_viser,
    up_direction,
    vertical_fov,
    viser_from_cam_from_world,
)


def _random_cam_from_world(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    R = quat_to_mat(torch.as_tensor(q / np.linalg.norm(q))).numpy()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    return T


@pytest.mark.parametrize("seed", range(5))
def test_roundtrip(seed):
    T = _random_cam_from_world(np.random.default_rng(seed))
    wxyz, position = viser_from_cam_from_world(T)
    np.testing.assert_allclose(cam_from_world_from_viser(wxyz, position), T, atol=1e-12)


def test_matches_viser_transforms():
    """viser reads (wxyz, position) as world_from_cam with a scalar-first quaternion."""
    tf = pytest.importorskip("viser.transforms")
    T = _random_cam_from_world(np.random.default_rng(7))
    wxyz, position = viser_from_cam_from_world(T)
    world_from_cam = tf.SE3.from_rotation_and_translation(tf.SO3(wxyz), position).as_matrix()
    np.testing.assert_allclose(world_from_cam @ T, np.eye(4), atol=1e-12)


def test_numerics_opencv_axes():
    """A camera at (0, 0, 1) looking down -z_world with its image x along +x_world."""
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # cam x = +x, cam y (down) = -y, cam z = -z
    world_from_cam[:3, 3] = [0.0, 0.0, 1.0]
    wxyz, position = viser_from_cam_from_world(np.linalg.inv(world_from_cam))
    np.testing.assert_allclose(position, [0, 0, 1])
    np.testing.assert_allclose(np.abs(wxyz), [0, 1, 0, 0], atol=1e-12)  # 180° about x
    T = cam_from_world_from_viser(wxyz, position)
    assert (T @ [0, 0, 0, 1])[2] == pytest.approx(1.0)  # the origin is 1 in front of the camera


def test_fov_roundtrip_and_centre():
    K = K_from_vertical_fov(math.radians(60), width=160, height=120)
    assert vertical_fov(K, 120) == pytest.approx(math.radians(60))
    assert (K[0, 2], K[1, 2]) == (79.5, 59.5)  # integer pixel centres
    assert K[0, 0] == K[1, 1] == pytest.approx(60 / math.tan(math.radians(30)))


def test_raises():
    with pytest.raises(ValueError, match="wxyz"):
        cam_from_world_from_viser(np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="fov"):
        K_from_vertical_fov(0.0, width=4, height=4)


def test_up_direction():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera y (down) along -y_world: up is +y
    np.testing.assert_allclose(up_direction(T[None]), [0, 1, 0])
