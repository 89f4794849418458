"""Replica, in the common pre-rendered (iMAP / NICE-SLAM) layout.

Expected under ``src``::

    cam_params.json                      (optional, here or per scene) {"camera": {"w", "h", "fx",
                                         "fy", "cx", "cy", "scale"}}
    {scene}/results/frame{i:06d}.jpg     RGB
    {scene}/results/depth{i:06d}.png     uint16, depth = value / scale metres (scale 6553.5), 0 = invalid
    {scene}/traj.txt                     one row of 16 numbers per frame: 4x4 camera-to-world, OpenCV axes

Metres. Without ``cam_params.json`` the published intrinsics of these renders are used
(1200x680, fx = fy = 600, cx = 599.5, cy = 339.5, already in the OpenCV pixel convention), and a
frame of another size is an error.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from z3d.data.adapters.base import (
    Adapter,
    AdapterInfo,
    Split,
    View,
    ViewRecord,
    clean_depth,
    expect_image_size,
    invert_pose,
    pinhole_K,
    read_json,
    read_matrix_rows,
    read_png16,
    read_rgb,
    scene_dirs_holding,
)

_FRAME = re.compile(r"^frame(\d+)\.(jpg|png)$")


@dataclass(frozen=True, kw_only=True)
class ReplicaCamera:
    """Intrinsics and depth scale of one set of Replica renders."""

    height: int = 680
    width: int = 1200
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 599.5
    cy: float = 339.5
    depth_scale: float = 6553.5  # PNG units per metre


def read_camera(path: Path) -> ReplicaCamera:
    """Parse ``cam_params.json`` (NICE-SLAM's key names)."""
    doc = read_json(path)
    cam = doc.get("camera") if isinstance(doc, dict) else None
    try:
        return ReplicaCamera(
            height=int(cam["h"]), width=int(cam["w"]), fx=float(cam["fx"]), fy=float(cam["fy"]),
            cx=float(cam["cx"]), cy=float(cam["cy"]), depth_scale=float(cam.get("scale", ReplicaCamera.depth_scale)),
        )  # fmt: skip
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"{path}: expected {{'camera': {{'w', 'h', 'fx', 'fy', 'cx', 'cy', 'scale'}}}}"
        ) from None


class ReplicaAdapter(Adapter):
    """Replica renders (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="replica",
        units="m",
        is_metric=True,
        default_split="train",
        licence="Replica research terms (non-commercial)",
        notes=("iMAP/NICE-SLAM renders of the Replica meshes",),
    )

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        return scene_dirs_holding(src, files=("traj.txt",), dirs=("results",))

    def _camera(self, src: Path, scene_id: str) -> ReplicaCamera:
        for path in (src / scene_id / "cam_params.json", src / "cam_params.json"):
            if path.is_file():
                return read_camera(path)
        return ReplicaCamera()

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        scene_dir = src / scene_id
        traj_path = scene_dir / "traj.txt"
        traj = read_matrix_rows(traj_path, columns=16).reshape(-1, 4, 4)  # [N, 4, 4]
        camera = self._camera(src, scene_id)
        records = []
        for path in sorted((scene_dir / "results").iterdir()):
            match = _FRAME.match(path.name)
            if match is None:
                continue
            index = int(match.group(1))
            if index >= traj.shape[0]:
                raise ValueError(f"{traj_path}: no pose for {path.name} (only {traj.shape[0]} rows)")
            records.append(
                ViewRecord(
                    name=f"{index:06d}",
                    load=lambda p=path, i=index: self._load(p, i, traj[i], camera, traj_path),
                )
            )
        return records

    def _load(
        self, rgb_path: Path, index: int, world_from_cam: np.ndarray, camera: ReplicaCamera, traj_path: Path
    ) -> View:
        depth_path = rgb_path.parent / f"depth{index:06d}.png"
        image = read_rgb(rgb_path)
        raw = read_png16(depth_path)
        size = (camera.height, camera.width)
        expect_image_size(image, size, path=rgb_path, what="frame (intrinsics are for this size)")
        expect_image_size(raw, size, path=depth_path, what="depth (intrinsics are for this size)")
        return View(
            name=f"{index:06d}",
            image=image,
            depth=clean_depth(raw.astype(np.float32) / camera.depth_scale),
            K=pinhole_K(camera.fx, camera.fy, camera.cx, camera.cy),
            cam_from_world=invert_pose(world_from_cam, where=f"{traj_path} (row {index + 1})"),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )
