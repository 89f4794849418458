"""Microsoft 7-Scenes (out-of-domain test) in its native layout.

Expected under ``src``::

    {scene}/TrainSplit.txt, TestSplit.txt     lines "sequence1", ... (optional)
    {scene}/seq-XX/frame-{i:06d}.color.png    640x480 8-bit RGB
    {scene}/seq-XX/frame-{i:06d}.depth.png    640x480 uint16 mm, 65535 = invalid (depth camera)
    {scene}/seq-XX/frame-{i:06d}.depth.proj.png   (optional) depth registered to the RGB camera
    {scene}/seq-XX/frame-{i:06d}.pose.txt     4x4 camera-to-world, OpenCV axes

One common-format scene per sequence (``chess/seq-03``), metres. The raw depth is in the
depth camera (f = 585) and is *not* registered to the colour image (f = 525); like
SimpleRecon / Spann3R we use ``depth.proj.png`` (registered, 0 invalid) with the RGB intrinsics
(525, 525, 320, 240) and the original pose. Without it, the raw depth is resampled into the RGB
camera assuming both share the optical centre (the ~2.5 cm baseline is ignored; recorded in
``meta["depth_registration"]``). Depth outside [1e-3, 10] m is invalid, as in Spann3R/CUT3R.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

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
    raw_partition,
    read_matrix_rows,
    read_png16,
    read_rgb,
)

IMAGE_SIZE = (480, 640)  # (H, W) of colour and depth frames
K_RGB = pinhole_K(525.0, 525.0, 320.0, 240.0)
K_DEPTH = pinhole_K(585.0, 585.0, 320.0, 240.0)
MM_PER_M = 1000.0
INVALID_RAW = 65535
MIN_DEPTH_M, MAX_DEPTH_M = 1e-3, 10.0
_SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
_SEQUENCE = re.compile(r"(\d+)")


def register_depth_to_rgb(depth_raw: np.ndarray) -> np.ndarray:
    """Resample depth-camera depth into the RGB camera, both at one optical centre.

    With a shared centre and orientation a ray has the same z in both cameras, so each RGB
    pixel takes the depth-camera pixel its ray passes through (nearest); pixels outside the
    narrower depth view stay 0.

    Shapes:
        depth_raw: [480, 640] -> [480, 640].
    """
    H, W = depth_raw.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    u_d = (u - K_RGB[0, 2]) * (K_DEPTH[0, 0] / K_RGB[0, 0]) + K_DEPTH[0, 2]
    v_d = (v - K_RGB[1, 2]) * (K_DEPTH[1, 1] / K_RGB[1, 1]) + K_DEPTH[1, 2]
    cols, rows = np.round(u_d).astype(int), np.round(v_d).astype(int)
    inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
    out = np.zeros_like(depth_raw)
    out[inside] = depth_raw[rows[inside], cols[inside]]
    return out


def _depth_mm_to_m(raw: np.ndarray) -> np.ndarray:
    depth = np.where(raw == INVALID_RAW, 0, raw).astype(np.float32) / MM_PER_M
    return clean_depth(depth, min_depth=MIN_DEPTH_M, max_depth=MAX_DEPTH_M)


class SevenScenesAdapter(Adapter):
    """7-Scenes sequences (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="7scenes",
        units="m",
        is_metric=True,
        default_split="ood",
        licence="Microsoft Research non-commercial licence (7-Scenes)",
        notes=("poses are KinectFusion pseudo ground truth",),
    )

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        found = []
        for scene_dir in sorted(p for p in src.iterdir() if p.is_dir()):
            seqs = sorted(p.name for p in scene_dir.glob("seq-*") if p.is_dir())
            split_file = scene_dir / _SPLIT_FILES[raw_partition(split)]
            if split_file.is_file():
                wanted = set()
                for line in split_file.read_text().split():
                    match = _SEQUENCE.search(line)
                    if match is None:
                        raise ValueError(f"{split_file}: cannot read a sequence number from {line!r}")
                    wanted.add(f"seq-{int(match.group(1)):02d}")
                seqs = [s for s in seqs if s in wanted]
            found += [f"{scene_dir.name}/{s}" for s in seqs]
        return found

    def _registered(self, seq_dir: Path) -> bool:
        return any(seq_dir.glob("frame-*.depth.proj.png"))

    def scene_meta(self, src: Path, scene_id: str) -> dict[str, Any]:
        method = "depth.proj.png" if self._registered(src / scene_id) else "shared_centre_resample"
        return {"depth_registration": method}

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        seq_dir = src / scene_id
        registered = self._registered(seq_dir)
        if not registered:
            warnings.warn(
                f"{seq_dir}: no frame-*.depth.proj.png; resampling raw depth into the RGB camera "
                "(ignores the depth-to-RGB baseline)",
                stacklevel=2,
            )
        frames = sorted(p.name[: -len(".color.png")] for p in seq_dir.glob("frame-*.color.png"))
        return [
            ViewRecord(name=f, load=lambda f=f: self._load(seq_dir, f, registered=registered)) for f in frames
        ]

    def _load(self, seq_dir: Path, frame: str, *, registered: bool) -> View:
        rgb_path = seq_dir / f"{frame}.color.png"
        depth_path = seq_dir / (f"{frame}.depth.proj.png" if registered else f"{frame}.depth.png")
        image = read_rgb(rgb_path)
        raw = read_png16(depth_path)
        expect_image_size(image, IMAGE_SIZE, path=rgb_path, what="colour frame")
        expect_image_size(raw, IMAGE_SIZE, path=depth_path, what="depth frame")
        if not registered:
            raw = register_depth_to_rgb(np.where(raw == INVALID_RAW, 0, raw))
        pose_path = seq_dir / f"{frame}.pose.txt"
        world_from_cam = read_matrix_rows(pose_path, columns=4)
        return View(
            name=frame,
            image=image,
            depth=_depth_mm_to_m(raw),
            K=K_RGB.copy(),
            cam_from_world=invert_pose(world_from_cam, where=str(pose_path)),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )
