"""MegaDepth (training) in its release layout: MVS depth plus the COLMAP SfM models.

Expected under ``src`` (the MVS part may also sit under ``phoenix/S6/zl548/MegaDepth_v1``, the
path inside the release archive)::

    MegaDepth_v1/{scene}/dense{k}/imgs/{name}.jpg          undistorted images
    MegaDepth_v1/{scene}/dense{k}/depths/{stem}.h5         dataset "depth": float32 planar z,
                                                           SfM scale, 0 = invalid (needs h5py)
    MegaDepth_v1_SfM/{scene}/sparse/manhattan/{k}/cameras.txt, images.txt   COLMAP text model

One common-format scene per ``{scene}/dense{k}``. Depth and poses share the SfM's arbitrary
scale: units ``relative``, not metric. Poses: COLMAP's ``(qw, qx, qy, qz, tx, ty, tz)`` is
world-to-camera with OpenCV axes. Intrinsics: like D2-Net, the SfM camera's focal length and
principal point are scaled by the ratio of the dense image size to the camera's size, and
radial distortion terms are dropped (the dense images are undistorted); COLMAP puts pixel
centres at +0.5, so ``c_opencv = c_colmap * scale - 0.5``. Images without a depth file, or
whose ``.h5`` is far smaller than a float32 map of that size (the ordinal / foreground masks
shipped for some images), are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from z3d.data.adapters.base import (
    Adapter,
    AdapterInfo,
    SkipScene,
    Split,
    View,
    ViewRecord,
    clean_depth,
    pinhole_K,
    pose_from_rotation_translation,
    read_h5,
    read_rgb,
    require_file,
    rigid_transform,
    rotation_from_quaternion_wxyz,
)

_MVS_ROOTS = ("MegaDepth_v1", "phoenix/S6/zl548/MegaDepth_v1")
# Parameters before the distortion terms: f or (fx, fy), then (cx, cy).
_MODELS = {"SIMPLE_PINHOLE": 1, "SIMPLE_RADIAL": 1, "RADIAL": 1, "PINHOLE": 2, "OPENCV": 2, "FULL_OPENCV": 2}
# A real float32 depth map of an image is about 4 bytes per pixel; the ordinal masks are far smaller.
_MIN_DEPTH_BYTES_PER_PIXEL = 0.4


@dataclass(frozen=True, kw_only=True)
class ColmapCamera:
    """A COLMAP camera reduced to pinhole parameters (COLMAP pixel convention)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True, kw_only=True)
class ColmapImage:
    """One registered image: world-to-camera pose and its camera id."""

    name: str
    camera_id: int
    cam_from_world: np.ndarray  # [4, 4]


def read_colmap_cameras(path: Path) -> dict[int, ColmapCamera]:
    """Parse ``cameras.txt`` (``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``)."""
    cameras = {}
    for line_no, line in enumerate(require_file(path).read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        try:
            cam_id, model, width, height = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(x) for x in parts[4:]]
        except (IndexError, ValueError):
            raise ValueError(f"{path}: line {line_no}: not a COLMAP camera line") from None
        if model not in _MODELS:
            raise ValueError(
                f"{path}: line {line_no}: unsupported camera model {model!r} ({sorted(_MODELS)})"
            )
        if _MODELS[model] == 1 and len(params) >= 3:
            fx = fy = params[0]
            cx, cy = params[1], params[2]
        elif _MODELS[model] == 2 and len(params) >= 4:
            fx, fy, cx, cy = params[:4]
        else:
            raise ValueError(f"{path}: line {line_no}: too few parameters for {model}")
        cameras[cam_id] = ColmapCamera(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy)
    return cameras


def read_colmap_images(path: Path) -> dict[str, ColmapImage]:
    """Parse ``images.txt``: two lines per image, the first ``ID QW QX QY QZ TX TY TZ CAM NAME``."""
    lines = [line for line in require_file(path).read_text().splitlines() if not line.startswith("#")]
    images = {}
    for i in range(0, len(lines), 2):
        if not lines[i].strip():
            continue
        parts = lines[i].split()
        try:
            qvec = [float(x) for x in parts[1:5]]
            tvec = [float(x) for x in parts[5:8]]
            cam_id, name = int(parts[8]), " ".join(parts[9:])
        except (IndexError, ValueError):
            raise ValueError(
                f"{path}: image line {lines[i][:60]!r} is not 'ID QW QX QY QZ TX TY TZ CAM NAME'"
            ) from None
        if not name or not np.isfinite(qvec + tvec).all() or np.linalg.norm(qvec) == 0:
            raise ValueError(f"{path}: image line {lines[i][:60]!r} has no name or a bad pose")
        pose = pose_from_rotation_translation(rotation_from_quaternion_wxyz(qvec), np.asarray(tvec))
        images[name] = ColmapImage(name=name, camera_id=cam_id, cam_from_world=pose)
    return images


def scaled_K(camera: ColmapCamera, width: int, height: int) -> np.ndarray:
    """OpenCV intrinsics for an image of ``width`` x ``height`` resampled from the camera's size.

    Shapes:
        -> [3, 3].
    """
    sx, sy = width / camera.width, height / camera.height
    return pinhole_K(camera.fx * sx, camera.fy * sy, camera.cx * sx - 0.5, camera.cy * sy - 0.5)


class MegaDepthAdapter(Adapter):
    """MegaDepth sub-scenes (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="megadepth",
        units="relative",
        is_metric=False,
        default_split="train",
        licence="MegaDepth research use; images are Flickr photos under their own licences",
        notes=(
            "COLMAP MVS depth and poses in SfM scale (not metric)",
            "distortion terms of the SfM cameras dropped",
        ),
    )

    def _mvs_root(self, src: Path) -> Path:
        return next((src / r for r in _MVS_ROOTS if (src / r).is_dir()), src / _MVS_ROOTS[0])

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        root = self._mvs_root(src)
        if not root.is_dir():
            return []
        found = []
        for dense in sorted(root.glob("*/dense*")):
            if (dense / "imgs").is_dir() and (dense / "depths").is_dir():
                found.append(f"{dense.parent.name}/{dense.name}")
        return found

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        scene, dense = scene_id.split("/")
        dense_dir = self._mvs_root(src) / scene / dense
        sparse_dir = src / "MegaDepth_v1_SfM" / scene / "sparse" / "manhattan" / dense.removeprefix("dense")
        if not (sparse_dir / "images.txt").is_file():
            raise SkipScene(f"{sparse_dir / 'images.txt'}: SfM model missing")
        cameras = read_colmap_cameras(sparse_dir / "cameras.txt")
        images = read_colmap_images(sparse_dir / "images.txt")
        records = []
        for name in sorted(images):
            rgb_path = dense_dir / "imgs" / name
            depth_path = dense_dir / "depths" / f"{Path(name).stem}.h5"
            if not (rgb_path.is_file() and depth_path.is_file()):
                continue
            with Image.open(rgb_path) as img:
                width, height = img.size
            if depth_path.stat().st_size < _MIN_DEPTH_BYTES_PER_PIXEL * width * height:
                continue  # an ordinal / foreground mask, not a depth map
            entry = images[name]
            if entry.camera_id not in cameras:
                raise ValueError(f"{sparse_dir / 'images.txt'}: {name}: unknown camera id {entry.camera_id}")
            records.append(
                ViewRecord(
                    name=name,
                    size=(height, width),
                    load=lambda r=rgb_path, d=depth_path, e=entry: self._load(
                        r, d, e, cameras[e.camera_id], sparse_dir
                    ),
                )
            )
        return records

    def _load(
        self, rgb_path: Path, depth_path: Path, entry: ColmapImage, camera: ColmapCamera, sparse_dir: Path
    ) -> View:
        image = read_rgb(rgb_path)
        depth = read_h5(depth_path, "depth")
        if depth.ndim != 2:
            raise ValueError(f"{depth_path}: depth: expected a 2-D map, got shape {depth.shape}")
        H, W = image.shape[:2]
        return View(
            name=entry.name,
            image=image,
            depth=clean_depth(depth),
            K=scaled_K(camera, W, H),
            cam_from_world=rigid_transform(
                entry.cam_from_world, where=f"{sparse_dir / 'images.txt'} ({entry.name})", field="pose"
            ),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )
