"""The inputs and outputs of ``z3d predict``: target-camera files in, depth files out.

Parsers of the three ``--targets`` formats (z3d JSON, nerfstudio ``transforms.json``, COLMAP
text; see :mod:`z3d.cli.predict`) return a :class:`TargetSet` or raise ``ValueError`` /
``FileNotFoundError`` naming the file and the field; :func:`write_outputs` writes a
prediction's files. Kept apart from the command so that ``z3d --help`` imports no numpy/torch.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from z3d.geometry.cameras import validate_cam_from_world, validate_intrinsics

_PALETTE = np.array(  # a perceptually ordered dark-blue -> yellow ramp (viridis-like stops)
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
)
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # flip camera y and z


@dataclass(frozen=True, kw_only=True)
class TargetSet:
    """Target cameras (and optional source poses) read from a ``--targets`` file.

    Shapes:
        cam_from_world [N, 4, 4] (OpenCV), K [N, 3, 3] (pixels, integer pixel centres),
        source_cam_from_world [S_src, 4, 4] or None.
    """

    names: tuple[str, ...]
    cam_from_world: np.ndarray
    K: np.ndarray
    sizes: tuple[tuple[int, int], ...]  # (width, height) per target
    source_cam_from_world: np.ndarray | None = None
    metric_scale: float | None = None
    notes: tuple[str, ...] = ()


# -- parsing --------------------------------------------------------------------------------------
def _matrix(entry: dict, key: str, shape: tuple[int, int], where: str) -> np.ndarray:
    if key not in entry:
        raise ValueError(f"{where}: missing field {key!r}")
    try:
        arr = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}.{key}: not a numeric matrix") from None
    if shape == (4, 4) and arr.shape == (3, 4):
        arr = np.vstack([arr, [0.0, 0.0, 0.0, 1.0]])
    if arr.shape != shape:
        raise ValueError(f"{where}.{key}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{where}.{key}: contains NaN or infinite values")
    return arr


def _number(entry: dict, key: str, where: str) -> float:
    """``entry[key]`` as a finite float; a string, null, bool or list is an error naming the field."""
    value = entry.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}.{key}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{where}.{key}: must be finite, got {value!r}")
    return float(value)


def _size(entry: dict, where: str) -> tuple[int, int]:
    out = []
    for key in ("width", "height"):
        value = entry.get(key)
        if value is None:
            raise ValueError(f"{where}: missing field {key!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value < 1:
            raise ValueError(f"{where}.{key}: expected a positive integer, got {value!r}")
        out.append(int(value))
    return out[0], out[1]


def _check_camera(T: np.ndarray, K: np.ndarray | None, where: str) -> None:
    validate_cam_from_world(torch.from_numpy(T), field=f"{where}.cam_from_world", atol=1e-4)
    if K is not None:
        validate_intrinsics(torch.from_numpy(K), field=f"{where}.K")


def _match_sources(by_name: dict[str, np.ndarray], image_names: list[str], path: Path) -> np.ndarray | None:
    """Source poses in ``--images`` order when every source image has one, else None."""
    if not by_name:
        return None
    missing = [n for n in image_names if n not in by_name]
    if missing:
        raise ValueError(f"{path}: poses given for some source images but not for {missing}")
    return np.stack([by_name[n] for n in image_names])


def _parse_z3d(doc: Any, path: Path, image_names: list[str]) -> TargetSet:
    if isinstance(doc, list):
        doc = {"targets": doc}
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a list of targets or an object with 'targets'")
    unknown = sorted(set(doc) - {"targets", "sources", "metric_scale"})
    if unknown:
        raise ValueError(f"{path}: unknown field(s) {unknown}; known: ['metric_scale', 'sources', 'targets']")
    targets = doc.get("targets")
    if not isinstance(targets, list) or not targets:
        raise ValueError(f"{path}: field 'targets' must be a non-empty list")
    names, poses, Ks, sizes = [], [], [], []
    for idx, entry in enumerate(targets):
        where = f"{path}: targets[{idx}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object")
        name = str(entry.get("name", f"target_{idx:03d}"))
        where = f"{where} ({name!r})"
        T = _matrix(entry, "cam_from_world", (4, 4), where)
        K = _matrix(entry, "K", (3, 3), where)
        _check_camera(T, K, where)
        names.append(name)
        poses.append(T)
        Ks.append(K)
        sizes.append(_size(entry, where))
    source_poses = None
    if doc.get("sources") is not None:
        sources = doc["sources"]
        if not isinstance(sources, list):
            raise ValueError(f"{path}: field 'sources' must be a list")
        by_name: dict[str, np.ndarray] = {}
        ordered = []
        for idx, entry in enumerate(sources):
            where = f"{path}: sources[{idx}]"
            if not isinstance(entry, dict):
                raise ValueError(f"{where}: expected an object")
            T = _matrix(entry, "cam_from_world", (4, 4), where)
            _check_camera(T, None, where)
            ordered.append(T)
            if "image" in entry:
                by_name[Path(str(entry["image"])).name] = T
        if len(by_name) == len(sources):
            source_poses = _match_sources(by_name, image_names, path)
        elif len(sources) != len(image_names):
            raise ValueError(f"{path}: {len(sources)} sources for {len(image_names)} --images")
        else:
            source_poses = np.stack(ordered)
    scale = doc.get("metric_scale")
    if scale is not None and not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"{path}: field 'metric_scale' must be a positive number, got {scale!r}")
    return TargetSet(
        names=tuple(names), cam_from_world=np.stack(poses), K=np.stack(Ks), sizes=tuple(sizes),
        source_cam_from_world=source_poses, metric_scale=None if scale is None else float(scale),
    )  # fmt: skip


def _parse_nerfstudio(doc: dict, path: Path, image_names: list[str]) -> TargetSet:
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: field 'frames' must be a non-empty list")
    names, poses, Ks, sizes, notes = [], [], [], [], []
    sources: dict[str, np.ndarray] = {}
    for idx, frame in enumerate(frames):
        where = f"{path}: frames[{idx}]"
        if not isinstance(frame, dict):
            raise ValueError(f"{where}: expected an object")
        merged = {**doc, **frame}  # per-frame intrinsics override the global ones
        c2w_gl = _matrix(frame, "transform_matrix", (4, 4), where)
        validate_cam_from_world(torch.from_numpy(c2w_gl), field=f"{where}.transform_matrix", atol=1e-4)
        world_from_cam = c2w_gl @ _OPENGL_TO_OPENCV  # OpenGL (x right, y up, z back) -> OpenCV
        T = np.linalg.inv(world_from_cam)
        file_name = Path(str(frame.get("file_path", f"frame_{idx:05d}"))).name
        if file_name in image_names:
            sources[file_name] = T
            continue
        for key in ("fl_x", "cx", "cy"):
            if key not in merged:
                raise ValueError(
                    f"{where}: missing intrinsics field {key!r} (neither in the frame nor global)"
                )
        fx = _number(merged, "fl_x", where)
        fy = _number(merged, "fl_y", where) if "fl_y" in merged else fx
        # nerfstudio's pixel centres sit at +0.5; z3d's at integers.
        cx, cy = _number(merged, "cx", where), _number(merged, "cy", where)
        K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0, 0, 1.0]])
        if not np.isfinite(K).all():
            raise ValueError(f"{where}: intrinsics contain NaN or infinite values")
        validate_intrinsics(torch.from_numpy(K), field=f"{where}.K")
        sizes.append(_size({"width": merged.get("w"), "height": merged.get("h")}, f"{where} (w/h)"))
        if any(_number(merged, k, where) != 0.0 for k in ("k1", "k2", "k3", "p1", "p2") if k in merged):
            notes.append(f"{file_name}: lens distortion ignored")
        names.append(Path(file_name).stem)
        poses.append(T)
        Ks.append(K)
    if not names:
        raise ValueError(f"{path}: every frame is a source image; no target cameras left")
    return TargetSet(
        names=tuple(names), cam_from_world=np.stack(poses), K=np.stack(Ks), sizes=tuple(sizes),
        source_cam_from_world=_match_sources(sources, image_names, path), notes=tuple(notes),
    )  # fmt: skip


_COLMAP_MODELS = {  # model -> (has separate fy, number of params)
    "SIMPLE_PINHOLE": (False, 3), "PINHOLE": (True, 4), "SIMPLE_RADIAL": (False, 4), "RADIAL": (False, 5),
    "OPENCV": (True, 8), "FULL_OPENCV": (True, 12), "SIMPLE_RADIAL_FISHEYE": (False, 4),
    "RADIAL_FISHEYE": (False, 5), "OPENCV_FISHEYE": (True, 8),
}  # fmt: skip


def _colmap_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: COLMAP file not found")
    return [line for line in path.read_text().splitlines() if not line.startswith("#")]


def _parse_colmap(directory: Path, image_names: list[str]) -> TargetSet:
    from z3d.geometry.pose_encoding import quat_to_mat

    cameras: dict[int, tuple[np.ndarray, tuple[int, int], bool]] = {}
    cam_path = directory / "cameras.txt"
    for lineno, line in enumerate(_colmap_lines(cam_path), start=1):
        tok = line.split()
        if not tok:
            continue
        where = f"{cam_path}: camera line {lineno}"
        if len(tok) < 5 or tok[1] not in _COLMAP_MODELS:
            raise ValueError(f"{where}: unsupported camera model {tok[1] if len(tok) > 1 else ''!r}")
        has_fy, count = _COLMAP_MODELS[tok[1]]
        try:
            cam_id, width, height = int(tok[0]), int(tok[2]), int(tok[3])
            p = [float(v) for v in tok[4:]]
        except ValueError:
            raise ValueError(f"{where}: non-numeric field") from None
        if len(p) != count:
            raise ValueError(f"{where}: {tok[1]} needs {count} params, got {len(p)}")
        fx, fy, cx, cy = (p[0], p[1], p[2], p[3]) if has_fy else (p[0], p[0], p[1], p[2])
        K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])  # COLMAP centres at +0.5
        if not np.isfinite(K).all():
            raise ValueError(f"{where}: NaN or infinite intrinsics")
        validate_intrinsics(torch.from_numpy(K), field=f"{where} K")
        cameras[cam_id] = (K, (width, height), count > (4 if has_fy else 3))
    img_path = directory / "images.txt"
    lines = _colmap_lines(img_path)
    names, poses, Ks, sizes, notes = [], [], [], [], []
    sources: dict[str, np.ndarray] = {}
    i = 0
    while i < len(lines):
        tok = lines[i].split()
        if not tok:
            i += 1
            continue
        where = f"{img_path}: image {tok[0]}"
        try:
            qw, qx, qy, qz, tx, ty, tz = (float(v) for v in tok[1:8])
            cam_id, name = int(tok[8]), " ".join(tok[9:])
        except (ValueError, IndexError):
            raise ValueError(f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'") from None
        i += 2  # the next line holds the image's 2D points
        if cam_id not in cameras:
            raise ValueError(f"{where}: CAMERA_ID {cam_id} is not in {cam_path} (target without intrinsics)")
        q = np.array([qx, qy, qz, qw])
        if (
            not np.isfinite(q).all()
            or not np.isfinite([tx, ty, tz]).all()
            or abs(np.linalg.norm(q) - 1) > 1e-3
        ):
            raise ValueError(f"{where}: the quaternion must be finite and unit length")
        T = np.eye(4)
        T[:3, :3] = quat_to_mat(torch.from_numpy(q)).numpy()
        T[:3, 3] = [tx, ty, tz]
        if Path(name).name in image_names:
            sources[Path(name).name] = T
            continue
        K, size, distorted = cameras[cam_id]
        if distorted:
            notes.append(f"{name}: lens distortion ignored")
        names.append(Path(name).stem)
        poses.append(T)
        Ks.append(K)
        sizes.append(size)
    if not names:
        raise ValueError(f"{img_path}: no target images (every image is a source, or the file is empty)")
    return TargetSet(
        names=tuple(names), cam_from_world=np.stack(poses), K=np.stack(Ks), sizes=tuple(sizes),
        source_cam_from_world=_match_sources(sources, image_names, img_path), notes=tuple(notes),
    )  # fmt: skip


def read_targets(path: Path, *, image_names: list[str]) -> TargetSet:
    """Read target cameras from a z3d JSON, a nerfstudio ``transforms.json`` or a COLMAP text model.

    Args:
        path: the ``--targets`` file or COLMAP directory.
        image_names: file names of the source images (they select the source poses).

    Raises:
        FileNotFoundError / ValueError: naming the file and the field.
    """
    path = Path(path)
    if path.is_dir() or path.suffix == ".txt":
        return _parse_colmap(path if path.is_dir() else path.parent, image_names)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: targets file not found")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    if isinstance(doc, dict) and "frames" in doc:
        return _parse_nerfstudio(doc, path, image_names)
    return _parse_z3d(doc, path, image_names)


# -- writing ---------------------------------------------------------------------------------------
def colorize(values: np.ndarray, *, valid: np.ndarray | None = None, invert: bool = False) -> np.ndarray:
    """Map values to RGB uint8 between their 2nd and 98th percentiles (invalid pixels black).

    Shapes:
        values [H, W] -> [H, W, 3].
    """
    valid = np.isfinite(values) & (valid if valid is not None else True)
    out = np.zeros((*values.shape, 3), dtype=np.uint8)
    if not valid.any():
        return out
    v = 1.0 / np.maximum(values, 1e-12) if invert else values
    lo, hi = np.percentile(v[valid], [2, 98])
    x = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1) * (len(_PALETTE) - 1)
    i0 = np.clip(np.floor(x).astype(int), 0, len(_PALETTE) - 2)
    frac = (x - i0)[..., None]
    rgb = _PALETTE[i0] * (1 - frac) + _PALETTE[i0 + 1] * frac
    out[valid] = np.round(rgb[valid]).astype(np.uint8)
    return out


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """A binary little-endian PLY of points ``[N, 3]`` float32 with colours ``[N, 3]`` uint8."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    record = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])
    data = np.empty(len(points), dtype=record)
    data["xyz"], data["rgb"] = points, colors
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.tobytes())


def _safe_names(names: tuple[str, ...]) -> list[str]:
    out: list[str] = []
    for name in names:
        base = re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "target"
        candidate, k = base, 1
        while candidate in out:
            candidate, k = f"{base}_{k}", k + 1
        out.append(candidate)
    return out


def write_outputs(
    directory: Path, prediction, targets: TargetSet, *, png_scale: float
) -> list[dict[str, Any]]:
    """Per target ``.npy`` / 16-bit ``.png`` / colour ``.png`` (+ std), one ``points.ply``, ``predictions.json``."""
    from PIL import Image

    from z3d.geometry.cameras import invert_rigid
    from z3d.geometry.projection import unproject_depth

    rows, all_points, all_colors = [], [], []
    for idx, name in enumerate(_safe_names(targets.names)):
        depth = prediction.depth[idx].numpy().astype(np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        files = {"depth_npy": f"{name}_depth.npy", "depth_png": f"{name}_depth.png",
                 "depth_color": f"{name}_depth_color.png"}  # fmt: skip
        np.save(directory / files["depth_npy"], depth)
        scaled = np.where(valid, np.round(depth * png_scale), 0)
        # 0 = invalid or beyond range, as predictions.json says (never a saturated 65535).
        stored = np.where(scaled <= 65535, scaled, 0).astype(np.uint16)
        Image.fromarray(stored).save(directory / files["depth_png"])
        color = colorize(depth, valid=valid, invert=True)
        Image.fromarray(color).save(directory / files["depth_color"])
        row: dict[str, Any] = {
            "name": targets.names[idx],
            "files": files,
            "saturated": int((scaled > 65535).sum()),
        }
        if prediction.depth_std is not None:
            std = prediction.depth_std[idx].numpy().astype(np.float32)
            files["std_npy"], files["std_png"] = f"{name}_std.npy", f"{name}_std.png"
            np.save(directory / files["std_npy"], std)
            Image.fromarray(colorize(std, valid=valid)).save(directory / files["std_png"])
            row["mean_std"] = float(std[valid].mean()) if valid.any() else float("nan")
        if prediction.depth_error is not None:  # the error head's expected |error|, in depth units
            error = prediction.depth_error[idx].numpy().astype(np.float32)
            files["error_npy"], files["error_png"] = (
                f"{name}_expected_error.npy",
                f"{name}_expected_error.png",
            )
            np.save(directory / files["error_npy"], error)
            Image.fromarray(colorize(error, valid=valid)).save(directory / files["error_png"])
            row["mean_expected_error"] = float(error[valid].mean()) if valid.any() else float("nan")
        if prediction.refined is not None:  # whether the depth refiner corrected this target
            row["refined"] = bool(prediction.refined[idx])
        world_from_cam = invert_rigid(prediction.targets_cam_from_world[idx].double())
        points = unproject_depth(
            torch.from_numpy(depth).double(),
            prediction.targets_K[idx].double(),
            world_from_cam=world_from_cam,
        ).numpy()  # [H, W, 3]
        all_points.append(points[valid].astype(np.float32))
        all_colors.append(color[valid])
        row["depth"] = (
            [float(np.min(depth[valid])), float(np.median(depth[valid])), float(np.max(depth[valid]))]
            if valid.any()
            else None
        )
        row["K"] = prediction.targets_K[idx].tolist()
        row["cam_from_world"] = prediction.targets_cam_from_world[idx].tolist()
        rows.append(row)
    write_ply(directory / "points.ply", np.concatenate(all_points), np.concatenate(all_colors))
    manifest = {
        "image_size": list(prediction.image_size),
        "scale": prediction.scale,
        "scale_source": prediction.scale_source,
        "depth_png_scale": png_scale,
        "depth_png_note": f"uint16 = round(depth * {png_scale}); 0 = invalid or beyond {65535 / png_scale:g}",
        "source_cam_from_world": prediction.source_cam_from_world.tolist(),
        "source_K": prediction.source_K.tolist(),
        "targets": rows,
        "notes": list(targets.notes),
    }
    (directory / "predictions.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return rows


def print_summary(rows: list[dict[str, Any]], prediction, out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"z3d predict -> {out}  (scale: {prediction.scale_source}, x{prediction.scale:.4g})")
    for col in ("target", "size", "depth min", "median", "max", "mean std", "mean exp. error", "refined"):
        table.add_column(col, justify="left" if col == "target" else "right")
    H, W = prediction.image_size
    for row in rows:
        d = row["depth"] or [float("nan")] * 3
        std = f"{row['mean_std']:.4g}" if "mean_std" in row else "-"
        error = f"{row['mean_expected_error']:.4g}" if "mean_expected_error" in row else "-"
        refined = ("yes" if row["refined"] else "no") if "refined" in row else "-"
        table.add_row(row["name"], f"{W}x{H}", *(f"{v:.4g}" for v in d), std, error, refined)
    Console().print(table)
