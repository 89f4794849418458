"""HM3D (or any Habitat scene) renders, in the DUSt3R / CroCo Habitat-render layout.

Expected under ``src``: any directory tree whose leaf scene directories hold, per view ``{key}``
(e.g. ``00000012_3``)::

    {key}.jpeg (or .jpg / .png)       RGB
    {key}_depth.exr                   float depth, planar z in metres, 0 = no hit (needs OpenEXR),
      or {key}_depth.npy              the same as a float32 array
    {key}_camera_params.json          either DUSt3R's OpenCV form
                                        {"camera_intrinsics": 3x3, "R_cam2world": 3x3, "t_cam2world": 3}
                                      or a raw habitat-sim sensor state (OpenGL axes, Y-up world)
                                        {"hfov": degrees, "position": [3], "rotation": [w, x, y, z]}

The scene id is the leaf directory relative to ``src`` (``hm3d/00800-TEEsavR23oF``). Views
sharing a scene directory share its world frame. A sensor state becomes
``world_from_cam = [R(q) diag(1, -1, -1) | position]`` with a centred principal point and
``f = (W/2) / tan(hfov/2)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from z3d.data.adapters.base import (
    Adapter,
    AdapterInfo,
    Split,
    View,
    ViewRecord,
    centred_K_from_fov,
    clean_depth,
    invert_pose,
    pose_from_rotation_translation,
    read_exr,
    read_json,
    read_npy,
    read_rgb,
    rotation_from_quaternion_wxyz,
    world_from_cam_opengl_to_opencv,
)

_CAMERA_SUFFIX = "_camera_params.json"
_IMAGE_SUFFIXES = (".jpeg", ".jpg", ".png")


def camera_from_params(params: dict, *, width: int, height: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``(K, world_from_cam)`` in OpenCV terms from either supported camera JSON form.

    Shapes:
        -> K [3, 3], world_from_cam [4, 4].
    """
    try:
        if "R_cam2world" in params:
            K = np.asarray(params["camera_intrinsics"], dtype=np.float64).reshape(3, 3)
            R = np.asarray(params["R_cam2world"], dtype=np.float64).reshape(3, 3)
            t = np.asarray(params["t_cam2world"], dtype=np.float64).reshape(3)
            return K, pose_from_rotation_translation(R, t)
        hfov = np.deg2rad(float(params["hfov"]))
        R_gl = rotation_from_quaternion_wxyz(np.asarray(params["rotation"], dtype=np.float64).reshape(4))
        position = np.asarray(params["position"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"{where}: expected camera_intrinsics / R_cam2world / t_cam2world, or hfov / position / rotation"
        ) from None
    if not 0 < hfov < np.pi:
        raise ValueError(f"{where}: hfov must be in (0, 180) degrees, got {np.rad2deg(hfov)}")
    world_from_cam_gl = pose_from_rotation_translation(R_gl, position)
    return centred_K_from_fov(width, height, hfov), world_from_cam_opengl_to_opencv(world_from_cam_gl)


class HM3DAdapter(Adapter):
    """Habitat renders of HM3D scenes (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="hm3d",
        units="m",
        is_metric=True,
        default_split="train",
        licence="Matterport HM3D academic, non-commercial EULA",
        notes=("habitat-sim depth sensor: planar z in metres",),
    )

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        # A scene is a directory holding camera files ("." when that is ``src`` itself).
        return sorted({p.parent.relative_to(src).as_posix() for p in src.rglob(f"*{_CAMERA_SUFFIX}")})

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        scene_dir = src / scene_id
        keys = sorted(p.name[: -len(_CAMERA_SUFFIX)] for p in scene_dir.glob(f"*{_CAMERA_SUFFIX}"))
        return [ViewRecord(name=k, load=lambda k=k: self._load(scene_dir, k)) for k in keys]

    def _load(self, scene_dir: Path, key: str) -> View:
        rgb_candidates = [scene_dir / f"{key}{s}" for s in _IMAGE_SUFFIXES]
        rgb_path = next((p for p in rgb_candidates if p.is_file()), rgb_candidates[0])
        image = read_rgb(rgb_path)
        exr_path, npy_path = scene_dir / f"{key}_depth.exr", scene_dir / f"{key}_depth.npy"
        if exr_path.is_file():
            depth, depth_path = read_exr(exr_path), exr_path
        elif npy_path.is_file():
            depth, depth_path = read_npy(npy_path, ndim=2), npy_path
        else:
            raise FileNotFoundError(f"{exr_path}: missing (nor {npy_path.name})")
        cam_path = scene_dir / f"{key}{_CAMERA_SUFFIX}"
        params = read_json(cam_path)
        if not isinstance(params, dict):
            raise ValueError(f"{cam_path}: expected a JSON object")
        H, W = image.shape[:2]
        K, world_from_cam = camera_from_params(params, width=W, height=H, where=str(cam_path))
        return View(
            name=key,
            image=image,
            depth=clean_depth(depth),
            K=K,
            cam_from_world=invert_pose(world_from_cam, where=str(cam_path)),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )
