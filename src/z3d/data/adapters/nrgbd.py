"""Neural RGB-D synthetic scenes (NRGBD; out-of-domain test) in their native layout.

Expected under ``src``::

    {scene}/images/img{i}.png        RGB (640x480)
    {scene}/depth/depth{i}.png       uint16 ground-truth depth in millimetres, 0 = invalid
    {scene}/focal.txt                one focal length in pixels
    {scene}/poses.txt                4N rows of 4 numbers: camera-to-world, OpenGL axes;
                                     a block containing nan marks an invalid pose (frame dropped)

Metres. The principal point is the image centre in OpenCV terms, ``((W-1)/2, (H-1)/2)`` (the
NeRF-style ray code uses ``(i + 0.5 - W/2)/f``). Poses are flipped to OpenCV axes. Depth outside
[1e-3, 10] m is invalid, as in Spann3R/CUT3R.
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
    clean_depth,
    invert_pose,
    pinhole_K,
    read_matrix_rows,
    read_png16,
    read_rgb,
    require_file,
    scene_dirs_holding,
    world_from_cam_opengl_to_opencv,
)

MM_PER_M = 1000.0
MIN_DEPTH_M, MAX_DEPTH_M = 1e-3, 10.0


def read_poses(path: Path) -> list[np.ndarray | None]:
    """Camera-to-world OpenGL poses from ``poses.txt``; ``None`` for a block with NaN.

    Shapes:
        -> N entries of [4, 4] (or None).
    """
    rows = read_matrix_rows(path, columns=4)
    if rows.shape[0] % 4:
        raise ValueError(f"{path}: expected 4 rows per pose, got {rows.shape[0]} rows")
    blocks = rows.reshape(-1, 4, 4)  # [N, 4, 4]
    return [None if not np.isfinite(b).all() else b for b in blocks]


def read_focal(path: Path) -> float:
    """The single focal length (pixels) in ``focal.txt``."""
    require_file(path)
    try:
        focal = float(path.read_text().split()[0])
    except (IndexError, ValueError):
        raise ValueError(f"{path}: expected one focal length in pixels") from None
    if not np.isfinite(focal) or focal <= 0:
        raise ValueError(f"{path}: focal length must be positive, got {focal}")
    return focal


class NRGBDAdapter(Adapter):
    """NRGBD scenes (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="nrgbd",
        units="m",
        is_metric=True,
        default_split="ood",
        licence="per scene CC-BY or CC0 (BlendSwap authors; see the Neural RGB-D repository README)",
        notes=("synthetic ground-truth depth (depth/), not depth_with_noise/",),
    )

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        return scene_dirs_holding(src, files=("poses.txt",), dirs=("images",))

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        scene_dir = src / scene_id
        poses = read_poses(scene_dir / "poses.txt")
        focal = read_focal(scene_dir / "focal.txt")
        return [
            ViewRecord(name=f"{i:06d}", load=lambda i=i, p=pose: self._load(scene_dir, i, p, focal))
            for i, pose in enumerate(poses)
            if pose is not None
        ]

    def _load(self, scene_dir: Path, index: int, world_from_cam_gl: np.ndarray, focal: float) -> View:
        rgb_path = scene_dir / "images" / f"img{index}.png"
        depth_path = scene_dir / "depth" / f"depth{index}.png"
        image = read_rgb(rgb_path)
        depth = read_png16(depth_path).astype(np.float32) / MM_PER_M
        H, W = depth.shape
        world_from_cam = world_from_cam_opengl_to_opencv(world_from_cam_gl)
        return View(
            name=f"{index:06d}",
            image=image,
            depth=clean_depth(depth, min_depth=MIN_DEPTH_M, max_depth=MAX_DEPTH_M),
            K=pinhole_K(focal, focal, (W - 1) / 2.0, (H - 1) / 2.0),
            cam_from_world=invert_pose(world_from_cam, where=f"{scene_dir / 'poses.txt'} (pose {index})"),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )
