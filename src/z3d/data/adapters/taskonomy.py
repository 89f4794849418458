"""Taskonomy buildings in their native per-building layout (or the Omnidata download layout).

Expected under ``src``, either per building ``{building}/{domain}/...`` or, as the Omnidata
tools download it, ``{domain}/taskonomy/{building}/...``, with domains::

    rgb/point_{P}_view_{V}_domain_rgb.png
    depth_zbuffer/point_{P}_view_{V}_domain_depth_zbuffer.png   uint16, depth = value / 512 m,
                                                                65535 = no geometry
    point_info/point_{P}_view_{V}_domain_fixatedpose.json       camera_location (world xyz),
        camera_rotation_final (Euler angles, static 'sxyz'), field_of_view_rads

Metres, planar z (``depth_zbuffer``, not ``depth_euclidean``). Intrinsics: square pixels,
centred, ``f = (W/2) / tan(fov/2)``. Pose: ``world_from_cam_gl = [R_sxyz(rotation) | location]``
with Blender (OpenGL) camera axes, flipped to OpenCV. Public loaders disagree on the axes, which
is why the tests check depth reprojection between views.
"""

from __future__ import annotations

import re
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
    read_json,
    read_png16,
    read_rgb,
    scene_dirs_holding,
    world_from_cam_opengl_to_opencv,
)

DEPTH_UNITS_PER_M = 512.0
INVALID_RAW = 65535
_DOMAINS = ("rgb", "depth_zbuffer", "point_info")
_POSE_FILE = re.compile(r"^(point_\d+_view_\d+)_domain_fixatedpose\.json$")


def rotation_from_euler_sxyz(angles: np.ndarray | list[float]) -> np.ndarray:
    """Rotation for Euler angles about static axes x, then y, then z: ``Rz(c) Ry(b) Rx(a)``.

    Shapes:
        angles: [3] -> [3, 3].
    """
    a, b, c = (float(x) for x in angles)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


class TaskonomyAdapter(Adapter):
    """Taskonomy buildings (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="taskonomy",
        units="m",
        is_metric=True,
        default_split="train",
        licence="Taskonomy / Omnidata research terms (check the download agreement)",
        notes=("depth_zbuffer (planar); poses from point_info camera_rotation_final (sxyz, Blender axes)",),
    )

    def _domain_dirs(self, src: Path, building: str) -> dict[str, Path]:
        omnidata = {d: src / d / "taskonomy" / building for d in _DOMAINS}
        if all(p.is_dir() for p in omnidata.values()):
            return omnidata
        return {d: src / building / d for d in _DOMAINS}

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        if (src / "point_info" / "taskonomy").is_dir():
            return sorted(p.name for p in (src / "point_info" / "taskonomy").iterdir() if p.is_dir())
        return scene_dirs_holding(src, dirs=_DOMAINS)

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        dirs = self._domain_dirs(src, scene_id)
        names = sorted(m.group(1) for p in dirs["point_info"].iterdir() if (m := _POSE_FILE.match(p.name)))
        return [ViewRecord(name=n, load=lambda n=n: self._load(dirs, n)) for n in names]

    def _load(self, dirs: dict[str, Path], name: str) -> View:
        rgb_path = dirs["rgb"] / f"{name}_domain_rgb.png"
        depth_path = dirs["depth_zbuffer"] / f"{name}_domain_depth_zbuffer.png"
        info_path = dirs["point_info"] / f"{name}_domain_fixatedpose.json"
        image = read_rgb(rgb_path)
        raw = read_png16(depth_path)
        depth = np.where(raw == INVALID_RAW, 0, raw).astype(np.float32) / DEPTH_UNITS_PER_M
        info = read_json(info_path)
        try:
            location = np.asarray(info["camera_location"], dtype=np.float64).reshape(3)
            rotation = np.asarray(info["camera_rotation_final"], dtype=np.float64).reshape(3)
            fov = float(info["field_of_view_rads"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(
                f"{info_path}: expected camera_location [3], camera_rotation_final [3], field_of_view_rads"
            ) from None
        if not 0 < fov < np.pi:
            raise ValueError(f"{info_path}: field_of_view_rads must be in (0, pi), got {fov}")
        world_from_cam_gl = pose_from_rotation_translation(rotation_from_euler_sxyz(rotation), location)
        H, W = raw.shape
        return View(
            name=name,
            image=image,
            depth=clean_depth(depth),
            K=centred_K_from_fov(W, H, fov),
            cam_from_world=invert_pose(
                world_from_cam_opengl_to_opencv(world_from_cam_gl), where=str(info_path)
            ),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )
