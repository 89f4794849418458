"""Apple Hypersim (training) in its release layout (HDF5 files; needs h5py).

Expected under ``src``::

    metadata_camera_parameters.csv          (optional) per-scene M_proj, image size, units scale
    metadata_images_split_scene_v1.csv      (optional) official split; selects scenes and frames
    ai_VVV_NNN/_detail/metadata_scene.csv   parameter_name,parameter_value incl. meters_per_asset_unit
    ai_VVV_NNN/_detail/cam_XX/camera_keyframe_orientations.hdf5   [N, 3, 3] camera-to-world, OpenGL axes
    ai_VVV_NNN/_detail/cam_XX/camera_keyframe_positions.hdf5      [N, 3] camera centres, asset units
    ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.depth_meters.hdf5   Euclidean distance (m)
    ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.render_entity_id.hdf5   (optional) -1 = none
    ai_VVV_NNN/images/scene_cam_XX_final_hdf5/frame.IIII.color.hdf5   HDR linear RGB
      or ai_VVV_NNN/images/scene_cam_XX_final_preview/frame.IIII.tonemap.jpg

Every HDF5 file holds one dataset named ``dataset``. One common-format scene per
``ai_VVV_NNN`` (all its camera trajectories share the scene's world frame), metres.

- Depth: ``depth_meters`` is the distance to the optical centre; z = distance / ||K^-1 [u, v, 1]||.
  NaN and ``render_entity_id == -1`` are invalid.
- Intrinsics: from the scene's OpenGL ``M_proj`` when the camera CSV is given, else the standard
  60 degree horizontal field of view with a centred principal point (f = 886.81 at 1024 wide).
  Scenes whose ``M_proj`` cannot be written as a pinhole ``K`` are skipped.
- Pose: ``world_from_cam = [R diag(1, -1, -1) | position * meters_per_asset_unit]``.
- RGB: the HDR image tone-mapped as in Hypersim's reference code (90th percentile brightness of
  valid pixels to 0.8 after gamma 1/2.2), else the shipped tone-mapped preview JPEG.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any

import numpy as np

from z3d.data.adapters.base import (
    Adapter,
    AdapterInfo,
    SkipScene,
    Split,
    View,
    ViewRecord,
    centred_K_from_fov,
    clean_depth,
    invert_pose,
    pose_from_rotation_translation,
    raw_partition,
    ray_lengths,
    read_h5,
    read_rgb,
    require_file,
    scene_dirs_holding,
    world_from_cam_opengl_to_opencv,
)

CAMERA_CSV = "metadata_camera_parameters.csv"
SPLIT_CSV = "metadata_images_split_scene_v1.csv"
STANDARD_FOV_X = np.pi / 3
_DEPTH_FILE = re.compile(r"^frame\.(\d+)\.depth_meters\.hdf5$")
_GEOMETRY_DIR = re.compile(r"^scene_(cam_\d+)_geometry_hdf5$")
_MAX_SKEW_TERM = 1e-6


def read_csv_rows(path: Path) -> list[dict[str, str]]:
    """A CSV file with a header row, as dictionaries."""
    with open(require_file(path), newline="") as fh:
        return list(csv.DictReader(fh))


def K_from_opengl_projection(M_proj: np.ndarray, width: int, height: int, *, where: str) -> np.ndarray:
    """OpenCV ``K`` of an OpenGL projection matrix (camera looks along -z, NDC y up).

    With ``x_ndc = (P00 x + P01 y + P02 z) / -z`` in OpenGL camera coordinates and
    ``u = (x_ndc + 1) W/2 - 0.5``, ``v = (1 - y_ndc) H/2 - 0.5`` (integer pixel centres):
    ``fx = P00 W/2``, ``skew = -P01 W/2``, ``cx = (1 - P02) W/2 - 0.5``, ``fy = P11 H/2``,
    ``cy = (1 + P12) H/2 - 0.5``; ``P10`` must be 0.

    Raises:
        SkipScene: the matrix has no pinhole form (``P10`` != 0, or not perspective).

    Shapes:
        M_proj: [4, 4] -> [3, 3].
    """
    P = M_proj
    if abs(P[1, 0]) > _MAX_SKEW_TERM or abs(P[3, 2] + 1) > 1e-6 or P[0, 0] <= 0 or P[1, 1] <= 0:
        raise SkipScene(f"{where}: M_proj has no pinhole form:\n{P}")
    return np.array(
        [
            [P[0, 0] * width / 2, -P[0, 1] * width / 2, (1 - P[0, 2]) * width / 2 - 0.5],
            [0.0, P[1, 1] * height / 2, (1 + P[1, 2]) * height / 2 - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )


def tonemap(rgb_hdr: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Hypersim's reference tone mapping to 8-bit sRGB-ish RGB.

    Scales so the 90th percentile brightness (0.3 R + 0.59 G + 0.11 B) of valid pixels maps to
    0.8 after gamma 1/2.2, then applies the gamma and clips to [0, 1].

    Shapes:
        rgb_hdr: [H, W, 3]; valid: [H, W] -> [H, W, 3] uint8.
    """
    rgb = np.nan_to_num(np.asarray(rgb_hdr, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    brightness = rgb @ np.array([0.3, 0.59, 0.11])  # [H, W]
    pool = brightness[valid] if valid.any() else brightness.reshape(-1)
    p90 = np.percentile(pool, 90)
    scale = 0.0 if p90 < 1e-4 else 0.8**2.2 / p90
    out = np.clip(np.power(np.maximum(scale * rgb, 0.0), 1 / 2.2), 0.0, 1.0)
    return np.round(out * 255).astype(np.uint8)


class HypersimAdapter(Adapter):
    """Hypersim scenes (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="hypersim",
        units="m",
        is_metric=True,
        default_split="train",
        licence="Hypersim images and labels CC BY-SA 3.0 (meshes not distributed)",
        notes=("depth_meters (distance) converted to planar z",),
    )

    def __init__(self) -> None:
        # The dataset-wide CSVs are consulted once per scene; parse each file once.
        self._csv_cache: dict[Path, list[dict[str, str]]] = {}

    def _global_csv(self, path: Path) -> list[dict[str, str]] | None:
        if not path.is_file():
            return None
        if path not in self._csv_cache:
            self._csv_cache[path] = read_csv_rows(path)
        return self._csv_cache[path]

    def _split_rows(self, src: Path) -> list[dict[str, str]] | None:
        return self._global_csv(src / SPLIT_CSV)

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        scenes = scene_dirs_holding(src, dirs=("images",), pattern="ai_*_*")
        rows = self._split_rows(src)
        if rows is not None:
            part = raw_partition(split)
            wanted = {r["scene_name"] for r in rows if r.get("split_partition_name") == part}
            scenes = [s for s in scenes if s in wanted]
        return scenes

    def _camera_row(self, src: Path, scene_id: str) -> dict[str, str] | None:
        rows = self._global_csv(src / CAMERA_CSV)
        return None if rows is None else next((r for r in rows if r.get("scene_name") == scene_id), None)

    def _meters_per_asset_unit(self, src: Path, scene_id: str, camera_row: dict[str, str] | None) -> float:
        path = src / scene_id / "_detail" / "metadata_scene.csv"
        if path.is_file():
            for row in read_csv_rows(path):
                if row.get("parameter_name") == "meters_per_asset_unit":
                    return float(row["parameter_value"])
            raise ValueError(f"{path}: no meters_per_asset_unit row")
        if camera_row is not None:
            return float(camera_row["settings_units_info_meters_scale"])
        raise FileNotFoundError(f"{path}: missing (needed for meters_per_asset_unit)")

    def scene_meta(self, src: Path, scene_id: str) -> dict[str, Any]:
        return {"intrinsics": "M_proj" if self._camera_row(src, scene_id) is not None else "standard 60 deg"}

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        scene_dir = src / scene_id
        camera_row = self._camera_row(src, scene_id)
        scale = self._meters_per_asset_unit(src, scene_id, camera_row)
        excluded = self._excluded_frames(src, scene_id)
        records = []
        for geo_dir in sorted((scene_dir / "images").iterdir()):
            cam_match = _GEOMETRY_DIR.match(geo_dir.name)
            if cam_match is None:
                continue
            cam = cam_match.group(1)
            frames = sorted(int(m.group(1)) for p in geo_dir.iterdir() if (m := _DEPTH_FILE.match(p.name)))
            frames = [f for f in frames if (cam, f) not in excluded]
            if not frames:
                continue
            cam_dir = scene_dir / "_detail" / cam
            orientations = read_h5(cam_dir / "camera_keyframe_orientations.hdf5", "dataset")  # [N, 3, 3]
            positions = read_h5(cam_dir / "camera_keyframe_positions.hdf5", "dataset")  # [N, 3]
            for frame in frames:
                if frame >= min(len(orientations), len(positions)):
                    raise ValueError(f"{cam_dir}: no keyframe pose for frame {frame}")
                world_from_cam_gl = pose_from_rotation_translation(
                    orientations[frame], positions[frame] * scale
                )
                records.append(
                    ViewRecord(
                        name=f"{cam}/{frame:04d}",
                        load=lambda c=cam, f=frame, T=world_from_cam_gl, w=str(cam_dir): self._load(
                            scene_dir, c, f, T, camera_row, where=w
                        ),
                    )
                )
        return records

    def _excluded_frames(self, src: Path, scene_id: str) -> set[tuple[str, int]]:
        rows = self._split_rows(src) or []
        return {
            (r["camera_name"], int(r["frame_id"]))
            for r in rows
            if r.get("scene_name") == scene_id and r.get("included_in_public_release", "True") != "True"
        }

    def _load(
        self, scene_dir: Path, cam: str, frame: int, world_from_cam_gl: np.ndarray,
        camera_row: dict[str, str] | None, *, where: str,
    ) -> View:  # fmt: skip
        geo = scene_dir / "images" / f"scene_{cam}_geometry_hdf5"
        depth_path = geo / f"frame.{frame:04d}.depth_meters.hdf5"
        distance = read_h5(depth_path, "dataset").astype(np.float64)
        if distance.ndim != 2:
            raise ValueError(f"{depth_path}: expected a 2-D map, got shape {distance.shape}")
        H, W = distance.shape
        valid = np.isfinite(distance)
        entity_path = geo / f"frame.{frame:04d}.render_entity_id.hdf5"
        if entity_path.is_file():
            entity = read_h5(entity_path, "dataset")
            if entity.shape != distance.shape:
                raise ValueError(f"{entity_path}: shape {entity.shape} does not match {depth_path.name}")
            valid &= entity != -1
        K = self._intrinsics(camera_row, W, H, where=str(depth_path))
        depth = np.where(valid, distance / ray_lengths(K, H, W), 0.0)
        image, rgb_path = self._image(scene_dir, cam, frame, valid)
        if image.shape[:2] != (H, W):
            raise ValueError(f"{rgb_path}: image is {image.shape[:2]}, depth {depth_path.name} is {(H, W)}")
        world_from_cam = world_from_cam_opengl_to_opencv(world_from_cam_gl)
        return View(
            name=f"{cam}/{frame:04d}",
            image=image,
            depth=clean_depth(depth),
            K=K,
            cam_from_world=invert_pose(world_from_cam, where=f"{where} (frame {frame})"),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )

    def _intrinsics(
        self, camera_row: dict[str, str] | None, width: int, height: int, *, where: str
    ) -> np.ndarray:
        if camera_row is None:
            return centred_K_from_fov(width, height, STANDARD_FOV_X)
        try:
            M_proj = np.array([[float(camera_row[f"M_proj_{r}{c}"]) for c in range(4)] for r in range(4)])
        except (KeyError, ValueError):
            raise ValueError(f"{CAMERA_CSV}: {camera_row.get('scene_name')}: bad M_proj columns") from None
        return K_from_opengl_projection(
            M_proj, width, height, where=f"{CAMERA_CSV} ({camera_row['scene_name']})"
        )

    def _image(self, scene_dir: Path, cam: str, frame: int, valid: np.ndarray) -> tuple[np.ndarray, Path]:
        hdr_path = scene_dir / "images" / f"scene_{cam}_final_hdf5" / f"frame.{frame:04d}.color.hdf5"
        if hdr_path.is_file():
            rgb = read_h5(hdr_path, "dataset")
            if rgb.ndim != 3 or rgb.shape[2] != 3:
                raise ValueError(f"{hdr_path}: expected [H, W, 3], got {rgb.shape}")
            if rgb.shape[:2] != valid.shape:
                raise ValueError(f"{hdr_path}: image is {rgb.shape[:2]}, depth is {valid.shape}")
            return tonemap(rgb, valid), hdr_path
        jpg_path = scene_dir / "images" / f"scene_{cam}_final_preview" / f"frame.{frame:04d}.tonemap.jpg"
        if not jpg_path.is_file():
            raise FileNotFoundError(f"{hdr_path}: missing (nor {jpg_path})")
        return read_rgb(jpg_path), jpg_path
