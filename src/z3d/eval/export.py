"""Demo exports of saved predictions: colour depth PNGs, 16-bit depth PNGs and PLY point clouds.

Every file is written through :func:`z3d.utils.io.atomic_path`, so an interrupted export never
leaves a half-written file behind. File names made by :func:`export_record`:

- ``<sample_id>_t<k>_<method-slug>.png``: colour-mapped depth of target ``k`` for each method,
  and ``<sample_id>_t<k>_gt.png`` for the GT, all with the GT's 2–98 % depth range of that view;
- ``<sample_id>_<method-slug>.ply``: the method's points of all target views (GT intrinsics and
  poses, pixels valid in the GT with a finite positive prediction), coloured by the target RGB;
- ``<sample_id>_gt.ply``: the GT points of the same views.

Method slugs are lowercase with every run of non-alphanumerics replaced by ``-``
(``"LVSM+3DFM"`` -> ``lvsm-3dfm``, ``"3DFM oracle"`` -> ``3dfm-oracle``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from z3d.eval.metrics.pointcloud import depth_to_world_points
from z3d.eval.records import PredictionRecord
from z3d.utils.io import atomic_path

__all__ = [
    "colorize_depth",
    "depth_range",
    "export_record",
    "load_depth_png16",
    "method_slug",
    "save_depth_png",
    "save_depth_png16",
    "valid_depth",
    "write_ply",
]

_UINT16_MAX = 65535


def method_slug(name: str) -> str:
    """File-name form of a method name: lowercase, each run of non-alphanumerics -> ``-``.

    Raises:
        ValueError: if nothing alphanumeric is left.
    """
    slug = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
    if not slug:
        raise ValueError(f"method name {name!r}: has no alphanumeric character to name files by")
    return slug


def _sample_stem(sample_id: str) -> str:
    """``sample_id`` made safe for a file name (case kept; ``/`` and the like -> ``-``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", sample_id).strip("-.") or "sample"


def valid_depth(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Pixels with depth: finite and > 0 (and ``valid`` where given).

    Shapes:
        depth, valid: [..., H, W] -> [..., H, W] bool.
    """
    ok = np.isfinite(depth) & (depth > 0)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != depth.shape:
            raise ValueError(f"valid: expected shape {depth.shape}, got {valid.shape}")
        ok &= valid.astype(bool)
    return ok


def depth_range(
    depth: np.ndarray, valid: np.ndarray | None = None, *, percentiles: tuple[float, float] = (2.0, 98.0)
) -> tuple[float, float]:
    """Robust colour range of a depth map: the given percentiles of its valid pixels.

    Falls back to ``(0, 1)`` with no valid pixel and widens a zero-width range.

    Shapes:
        depth, valid: [..., H, W].
    """
    depth = np.asarray(depth, dtype=np.float64)
    values = depth[valid_depth(depth, valid)]
    if values.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(values, percentiles))
    if hi <= lo:  # a flat map: give the colour map some width around the value
        lo, hi = lo - 0.5 * max(abs(lo), 1e-6), hi + 0.5 * max(abs(hi), 1e-6)
    return lo, hi


def colorize_depth(
    depth: np.ndarray,
    *,
    vmin: float | None = None,
    vmax: float | None = None,
    valid: np.ndarray | None = None,
    cmap: str = "turbo",
) -> np.ndarray:
    """Colour-map a depth map to 8-bit RGB; invalid pixels (not finite, <= 0, not ``valid``) black.

    Args:
        depth: Depth map.
        vmin: Depth at the bottom of the colour map (default: 2nd percentile of valid depth).
        vmax: Depth at the top (default: 98th percentile); values outside are clipped.
        valid: Optional extra validity mask.
        cmap: A matplotlib colour-map name.

    Returns:
        ``uint8`` RGB image.

    Shapes:
        depth, valid: [H, W] -> [H, W, 3].
    """
    from matplotlib import colormaps  # matplotlib is only needed once something is drawn

    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected shape [H, W], got {depth.shape}")
    ok = valid_depth(depth, valid)
    lo, hi = depth_range(depth, ok)
    lo = lo if vmin is None else float(vmin)
    hi = hi if vmax is None else float(vmax)
    scaled = np.clip((np.where(ok, depth, lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgb = colormaps[cmap](scaled)[..., :3]  # [H, W, 3] floats in [0, 1]
    rgb[~ok] = 0.0
    return np.round(rgb * 255).astype(np.uint8)


def save_depth_png(
    depth: np.ndarray,
    path: str | Path,
    *,
    vmin: float | None = None,
    vmax: float | None = None,
    valid: np.ndarray | None = None,
    cmap: str = "turbo",
) -> Path:
    """Write :func:`colorize_depth` of ``depth`` as an 8-bit RGB PNG (invalid pixels black).

    Shapes:
        depth, valid: [H, W].
    """
    from PIL import Image

    rgb = colorize_depth(depth, vmin=vmin, vmax=vmax, valid=valid, cmap=cmap)
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(rgb).save(tmp, format="PNG")
    return path


def save_depth_png16(
    depth: np.ndarray, path: str | Path, *, scale: float = 1000.0, valid: np.ndarray | None = None
) -> Path:
    """Write depth as a single-channel ``uint16`` PNG: ``round(depth * scale)``, 0 = invalid.

    With the default ``scale=1000`` and depth in metres the stored values are millimetres (the
    common Kinect / ScanNet convention); read back with :func:`load_depth_png16`. Invalid pixels
    (not finite, <= 0, or not ``valid``) are stored as 0. Valid depth is clipped to
    ``[1, 65535]`` stored units (1 mm to 65.535 m at the default scale), so a valid pixel never
    reads back as invalid.

    Shapes:
        depth, valid: [H, W].
    """
    from PIL import Image

    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected shape [H, W], got {depth.shape}")
    if not scale > 0:
        raise ValueError(f"scale: expected > 0, got {scale}")
    ok = valid_depth(depth, valid)
    stored = np.clip(np.round(np.where(ok, depth, 0.0) * scale), 1, _UINT16_MAX)
    stored = np.where(ok, stored, 0).astype(np.uint16)
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(stored).save(tmp, format="PNG")
    return path


def load_depth_png16(path: str | Path, *, scale: float = 1000.0) -> np.ndarray:
    """Read a :func:`save_depth_png16` file back to depth (``stored / scale``; 0 = invalid).

    Shapes:
        -> [H, W] float32.
    """
    from PIL import Image

    with Image.open(path) as image:
        stored = np.asarray(image)
    if stored.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel 16-bit PNG, got shape {stored.shape}")
    return (stored.astype(np.float64) / scale).astype(np.float32)


def write_ply(
    path: str | Path, points: np.ndarray, colors: np.ndarray | None = None, *, binary: bool = True
) -> Path:
    """Write a point cloud as PLY (binary little-endian by default, else ASCII).

    Vertices are ``float x, y, z`` plus ``uchar red, green, blue`` when ``colors`` is given.

    Args:
        path: Output ``.ply`` file.
        points: Point coordinates (any frame; stored as float32).
        colors: Optional ``uint8`` RGB per point.
        binary: Binary (compact) or ASCII (readable) body.

    Returns:
        ``path``.

    Shapes:
        points: [N, 3]; colors: [N, 3].
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape [N, 3], got {points.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors: expected shape {points.shape}, got {colors.shape}")
        if colors.dtype != np.uint8:
            raise ValueError(f"colors: expected dtype uint8, got {colors.dtype}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(points), dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = points.T
    if colors is not None:
        vertices["red"], vertices["green"], vertices["blue"] = colors.T
    ply_types = {"<f4": "float", "u1": "uchar"}
    header = [
        "ply",
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
        f"element vertex {len(points)}",
        *(f"property {ply_types[dtype]} {name}" for name, dtype in fields),
        "end_header",
    ]
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            f.write(vertices.tobytes())
        else:
            for row in vertices.tolist():
                f.write(
                    (" ".join(f"{v:.7g}" if isinstance(v, float) else str(v) for v in row) + "\n").encode()
                )
    return path


def _target_points(
    record: PredictionRecord, depth: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points of ``depth`` at ``valid`` pixels (GT cameras) and their target-RGB colours.

    Shapes:
        depth, valid: [S_tgt, H, W] -> points [N, 3], colors [N, 3] uint8.
    """
    points = depth_to_world_points(
        torch.from_numpy(np.where(valid, depth, 1.0).astype(np.float64)),
        torch.from_numpy(record.K.astype(np.float64)),
        torch.from_numpy(record.cam_from_world.astype(np.float64)),
        torch.from_numpy(valid),
    )  # [N, 3]
    rgb = np.moveaxis(record.target_images, 1, -1)  # [S_tgt, H, W, 3]
    colors = np.round(np.clip(rgb[valid], 0.0, 1.0) * 255).astype(np.uint8)  # [N, 3]
    return points, colors


def export_record(
    record: PredictionRecord,
    out_dir: str | Path,
    *,
    methods: Sequence[str] | None = None,
    cmap: str = "turbo",
) -> list[Path]:
    """Write one record's demo files (see the module docstring for the names).

    Args:
        record: The saved predictions of one sample.
        out_dir: Output directory (created).
        methods: Methods to export (default: all of the record's); each must be in the record.
        cmap: Colour map of the depth PNGs.

    Returns:
        The written paths: per target the GT PNG then one PNG per method, then the GT PLY and
        one PLY per method.

    Raises:
        ValueError: on a method the record lacks, or two methods with the same slug.
    """
    out_dir = Path(out_dir)
    names = list(record.methods if methods is None else methods)
    missing = [m for m in names if m not in record.depth]
    if missing:
        raise ValueError(f"methods {missing}: not in record {record.sample_id!r} (has {record.methods})")
    slugs = {m: method_slug(m) for m in names}
    if len(set(slugs.values())) != len(slugs) or "gt" in slugs.values():
        raise ValueError(f"methods {names}: file-name slugs {list(slugs.values())} collide")
    stem = _sample_stem(record.sample_id)
    gt_ok = valid_depth(record.gt_depth, record.gt_valid)  # [S_tgt, H, W]
    written: list[Path] = []
    for k in range(record.gt_depth.shape[0]):
        vmin, vmax = depth_range(record.gt_depth[k], gt_ok[k])
        maps = {"gt": (record.gt_depth[k], gt_ok[k])}
        maps |= {slugs[m]: (record.depth[m][k], None) for m in names}
        for slug, (depth, valid) in maps.items():
            png = out_dir / f"{stem}_t{k}_{slug}.png"
            written.append(save_depth_png(depth, png, vmin=vmin, vmax=vmax, valid=valid, cmap=cmap))
    written.append(write_ply(out_dir / f"{stem}_gt.ply", *_target_points(record, record.gt_depth, gt_ok)))
    for m in names:
        pred_ok = gt_ok & valid_depth(record.depth[m])
        ply = out_dir / f"{stem}_{slugs[m]}.ply"
        written.append(write_ply(ply, *_target_points(record, record.depth[m], pred_ok)))
    return written
