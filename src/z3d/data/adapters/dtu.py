"""DTU (out-of-domain test): the MVSNet test-set layout plus Spann3R's rendered depth and masks.

Expected under ``src``::

    scan{N}/images/{id:08d}.jpg          1600x1200 RGB
    scan{N}/cams/{id:08d}_cam.txt        "extrinsic" + 4x4 world-to-camera (OpenCV, millimetres),
                                         "intrinsic" + 3x3 K (for the full-size image),
                                         then depth_min depth_interval [...]
    scan{N}/depths/{id:08d}.npy          depth rendered from the reference mesh, mm, 0 = background
    scan{N}/binary_masks/{id:08d}.png    (optional) object mask; binarised at 0.5, eroded 10x10 px,
                                         multiplied into the depth (Spann3R's protocol)

Units are **millimetres** (``is_metric`` True), as DTU's cameras and metrics are. DTU ships no
depth maps; the rendered ones come with the Spann3R DTU package. ``pair.txt`` is not needed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from scipy.ndimage import binary_erosion

from z3d.data.adapters.base import (
    Adapter,
    AdapterInfo,
    Split,
    View,
    ViewRecord,
    clean_depth,
    read_npy,
    read_rgb,
    require_file,
    rigid_transform,
    scene_dirs_holding,
)

MASK_EROSION_PX = 10


def read_mvsnet_cam(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(cam_from_world, K)`` from an MVSNet ``_cam.txt`` (tokens ``extrinsic`` and ``intrinsic``).

    Shapes:
        -> cam_from_world [4, 4], K [3, 3].
    """
    tokens = require_file(path).read_text().split()
    out = []
    for key, count in (("extrinsic", 16), ("intrinsic", 9)):
        if key not in tokens:
            raise ValueError(f"{path}: no {key!r} block")
        start = tokens.index(key) + 1
        try:
            values = [float(x) for x in tokens[start : start + count]]
        except ValueError:
            raise ValueError(f"{path}: {key}: expected {count} numbers") from None
        if len(values) != count:
            raise ValueError(f"{path}: {key}: expected {count} numbers, got {len(values)}")
        out.append(np.asarray(values, dtype=np.float64))
    return out[0].reshape(4, 4), out[1].reshape(3, 3)


def read_object_mask(path: Path, size: tuple[int, int], *, erosion_px: int = MASK_EROSION_PX) -> np.ndarray:
    """Binarised (at 0.5), nearest-resized and eroded object mask.

    Shapes:
        -> [H, W] bool with ``size`` = (H, W).
    """
    require_file(path)
    try:
        with Image.open(path) as img:
            grey = img.convert("L")
            if grey.size != (size[1], size[0]):
                grey = grey.resize((size[1], size[0]), resample=Image.Resampling.NEAREST)
            mask = np.asarray(grey) >= 128
    except OSError as err:
        raise ValueError(f"{path}: not a readable mask image ({err})") from None
    if erosion_px > 0:
        mask = binary_erosion(mask, structure=np.ones((erosion_px, erosion_px), dtype=bool))
    return mask


class DTUAdapter(Adapter):
    """DTU scans (see the module docstring for the layout)."""

    info = AdapterInfo(
        dataset="dtu",
        units="mm",
        is_metric=True,
        default_split="ood",
        licence="DTU Robot Image Data Sets, research use",
        notes=("depth rendered from the DTU reference meshes (Spann3R package), object-masked",),
    )

    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        return scene_dirs_holding(src, dirs=("cams", "images"), pattern="scan*")

    def scene_meta(self, src: Path, scene_id: str) -> dict[str, Any]:
        masked = (src / scene_id / "binary_masks").is_dir()
        return {"object_mask": f"binary_masks eroded {MASK_EROSION_PX} px" if masked else None}

    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        scan_dir = src / scene_id
        stems = sorted(p.stem for p in (scan_dir / "images").glob("*.jpg"))
        return [ViewRecord(name=s, load=lambda s=s: self._load(scan_dir, s)) for s in stems]

    def _load(self, scan_dir: Path, stem: str) -> View:
        rgb_path = scan_dir / "images" / f"{stem}.jpg"
        cam_path = scan_dir / "cams" / f"{stem}_cam.txt"
        image = read_rgb(rgb_path)
        depth_path = scan_dir / "depths" / f"{stem}.npy"
        depth = np.nan_to_num(read_npy(depth_path, ndim=2).astype(np.float32), nan=0.0)
        mask_path = scan_dir / "binary_masks" / f"{stem}.png"
        if mask_path.is_file():
            depth = depth * read_object_mask(mask_path, depth.shape)
        cam_from_world, K = read_mvsnet_cam(cam_path)
        return View(
            name=stem,
            image=image,
            depth=clean_depth(depth),
            K=K,
            cam_from_world=rigid_transform(cam_from_world, where=str(cam_path), field="extrinsic"),
            source=str(rgb_path),
            depth_source=str(depth_path),
        )
