"""Camera conventions between z3d and viser.

z3d stores ``cam_from_world`` (OpenCV: x right, y down, z forward; world -> camera) and ``K``
in pixels with integer pixel centres. viser places a scene node by ``(wxyz, position)``:
the rotation (unit quaternion, scalar first) and translation of its *local -> parent*
transform, i.e. ``world_from_cam`` for a camera node. viser's frustums and client cameras
use OpenCV axes too (+z look, -y up), so the conversion is an inversion plus a quaternion,
no axis flip. viser's frustum ``fov`` is the vertical field of view in radians.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from z3d.geometry.cameras import invert_rigid
from z3d.geometry.pose_encoding import mat_to_quat, quat_to_mat

__all__ = [
    "K_from_vertical_fov",
    "cam_from_world_from_viser",
    "up_direction",
    "vertical_fov",
    "viser_from_cam_from_world",
]


def viser_from_cam_from_world(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """viser ``(wxyz, position)`` of a camera node from its z3d ``cam_from_world``.

    Shapes:
        cam_from_world [4, 4] (OpenCV, world -> camera) -> wxyz [4], position [3].
    """
    world_from_cam = invert_rigid(torch.as_tensor(np.asarray(cam_from_world, dtype=np.float64)))
    xyzw = mat_to_quat(world_from_cam[:3, :3]).numpy()  # z3d's quaternions are scalar last
    wxyz = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return wxyz, world_from_cam[:3, 3].numpy().copy()


def cam_from_world_from_viser(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """z3d ``cam_from_world`` (OpenCV, world -> camera) of a viser camera node pose.

    Shapes:
        wxyz [4] (scalar first, normalised here), position [3] -> [4, 4] float64.
    """
    q = np.asarray(wxyz, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"wxyz: not a rotation quaternion ({q.tolist()})")
    xyzw = torch.as_tensor(np.array([q[1], q[2], q[3], q[0]]) / norm)
    world_from_cam = torch.eye(4, dtype=torch.float64)
    world_from_cam[:3, :3] = quat_to_mat(xyzw)
    world_from_cam[:3, 3] = torch.as_tensor(np.asarray(position, dtype=np.float64))
    return invert_rigid(world_from_cam).numpy()


def vertical_fov(K: np.ndarray, height: int) -> float:
    """Vertical field of view (radians) of intrinsics ``K`` on an image ``height`` pixels tall.

    With integer pixel centres the image spans ``[-0.5, height - 0.5]``: half-height ``height / 2``.
    """
    return 2.0 * math.atan(0.5 * height / float(K[1][1]))


def K_from_vertical_fov(fov: float, *, width: int, height: int) -> np.ndarray:
    """Square-pixel intrinsics (principal point at the centre, integer pixel centres).

    Shapes:
        -> [3, 3] float64.
    """
    if not (0.0 < fov < math.pi):
        raise ValueError(f"fov: {fov} rad is not in (0, pi)")
    f = 0.5 * height / math.tan(0.5 * fov)
    return np.array([[f, 0.0, 0.5 * (width - 1)], [0.0, f, 0.5 * (height - 1)], [0.0, 0.0, 1.0]])


def up_direction(cam_from_world: np.ndarray) -> np.ndarray:
    """The world's up direction as the cameras see it: the mean of their -y axes, normalised.

    Shapes:
        cam_from_world [S, 4, 4] -> [3].
    """
    # Row 1 of cam_from_world's rotation is the camera's y axis (down) in world coordinates.
    down = np.asarray(cam_from_world, dtype=np.float64)[:, 1, :3].mean(axis=0)  # [3]
    norm = float(np.linalg.norm(down))
    return -down / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
