"""The common scene format: one directory of numpy arrays plus a validated ``scene.json``.

Every dataset adapter and the toy-world renderer write scenes through :func:`write_scene`;
every consumer reads them through :func:`read_scene`. On disk, per scene::

    <root>/<split>/<name>/
      scene.json      format/version, name, split, units, is_metric, height, width, num_views,
                      K [N,3,3] and cam_from_world [N,4,4] (float64, OpenCV), sequences, meta,
                      which optional arrays exist, mesh_path
      rgb.npy         [N, H, W, 3] uint8 RGB
      depth.npy       [N, H, W] float32 z-depth in ``units``; invalid = 0, never NaN
      ldi.npy         (optional) [N, L, H, W] float32 first L surfaces along each ray, 0 = none
      instance.npy    (optional) [N, H, W] int32, -1 = background / none
      overlap.npy     (optional) [N, N] float32 co-visibility, symmetric, diagonal 1
      <mesh file>     (optional) reference mesh, named by ``mesh_path``

``valid`` is not stored: it is ``depth > 0`` (the writer zeroes depth wherever a given
``valid`` is false). Sequence keys are ``"{k}to{m}"`` optionally followed by ``":{bucket}"``
(e.g. ``"2to4:low"``); each sequence lists ``k`` source view indices then ``m`` targets.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from z3d.utils.io import atomic_dir, atomic_path, read_json_object, write_json_atomic

FORMAT_NAME = "z3d-scene"
FORMAT_VERSION = 1
SPLITS = ("train", "test", "ood")
UNITS = ("m", "mm", "relative")
SCENE_JSON = "scene.json"
ARRAY_FILES = {"rgb": "rgb.npy", "depth": "depth.npy", "ldi": "ldi.npy", "instance": "instance.npy"}
OVERLAP_FILE = "overlap.npy"
OPTIONAL_ARRAYS = ("ldi", "instance", "overlap")
SEQUENCE_KEY = re.compile(r"^(?P<k>[1-9]\d*)to(?P<m>[1-9]\d*)(?::(?P<bucket>[A-Za-z0-9_-]+))?$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


@dataclass(kw_only=True)
class Scene:
    """One scene of posed RGB-D views (see the module docstring for the on-disk layout).

    Cameras are OpenCV (x right, y down, z forward); ``K`` is in pixels with integer pixel
    centres; ``cam_from_world`` maps world points to camera points.

    Shapes:
        images [N, H, W, 3] uint8, depth [N, H, W] float32, valid [N, H, W] bool,
        K [N, 3, 3], cam_from_world [N, 4, 4], ldi [N, L, H, W], instance [N, H, W],
        overlap [N, N].
    """

    name: str
    split: Literal["train", "test", "ood"]
    images: np.ndarray
    depth: np.ndarray
    valid: np.ndarray | None = None  # derived as depth > 0 & finite when not given
    K: np.ndarray
    cam_from_world: np.ndarray
    units: Literal["m", "mm", "relative"]
    is_metric: bool
    ldi: np.ndarray | None = None
    instance: np.ndarray | None = None
    mesh_path: str | None = None
    overlap: np.ndarray | None = None
    sequences: dict[str, list[list[int]]] | None = None
    meta: dict = field(default_factory=dict)
    scene_dir: Path | None = None  # set by read_scene; resolves a relative mesh_path

    def __post_init__(self) -> None:
        if self.valid is None and isinstance(self.depth, np.ndarray):
            self.valid = _derive_valid(self.depth)

    @property
    def num_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def mesh_file(self) -> Path | None:
        """Absolute path of the reference mesh, when there is one and the scene came from disk."""
        if self.mesh_path is None:
            return None
        path = Path(self.mesh_path)
        if not path.is_absolute() and self.scene_dir is not None:
            path = self.scene_dir / path
        return path


@dataclass(frozen=True, kw_only=True)
class SceneHeader:
    """The validated contents of ``scene.json`` (no pixel arrays): cheap to read for indexing.

    Shapes:
        K [N, 3, 3] float64, cam_from_world [N, 4, 4] float64.
    """

    scene_dir: Path
    name: str
    split: str
    units: str
    is_metric: bool
    height: int
    width: int
    num_views: int
    num_layers: int | None
    arrays: tuple[str, ...]
    K: np.ndarray
    cam_from_world: np.ndarray
    mesh_path: str | None
    sequences: dict[str, list[list[int]]] | None
    meta: dict


def parse_sequence_key(key: str) -> tuple[int, int, str | None]:
    """Split ``"2to4:low"`` into ``(2, 4, "low")``; raises ValueError for a malformed key."""
    match = SEQUENCE_KEY.match(key)
    if match is None:
        raise ValueError(f"sequences: key {key!r} is not of the form '<k>to<m>' or '<k>to<m>:<bucket>'")
    return int(match["k"]), int(match["m"]), match["bucket"]


def _derive_valid(depth: np.ndarray, *, chunk: int = 64) -> np.ndarray:
    """``depth > 0 & finite``, a few views at a time so a memory-mapped depth is never copied whole."""
    valid = np.empty(depth.shape, dtype=bool)
    for start in range(0, depth.shape[0], chunk):
        block = np.asarray(depth[start : start + chunk])
        valid[start : start + chunk] = np.isfinite(block) & (block > 0)
    return valid


def _fail(where: str, message: str) -> ValueError:
    return ValueError(f"{where}: {message}")


def _check_array(
    arr: Any, *, where: str, field: str, shape: tuple[int | None, ...], dtype: type | tuple
) -> None:
    """Check rank, sizes (None = any) and dtype of one array."""
    if not isinstance(arr, np.ndarray):
        raise _fail(where, f"{field}: expected a numpy array, got {type(arr).__name__}")
    dtypes = dtype if isinstance(dtype, tuple) else (dtype,)
    if not any(arr.dtype == np.dtype(d) for d in dtypes):
        names = " or ".join(np.dtype(d).name for d in dtypes)
        raise _fail(where, f"{field}: expected dtype {names}, got {arr.dtype}")
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        spec = tuple("?" if s is None else s for s in shape)
        raise _fail(where, f"{field}: expected shape {spec}, got {tuple(arr.shape)}")


def _check_cameras(K: np.ndarray, cam_from_world: np.ndarray, *, where: str) -> None:
    """Finite, valid intrinsics and rigid poses; errors name the view index."""
    import torch

    from z3d.geometry.cameras import validate_cam_from_world, validate_intrinsics

    for name, arr in (("K", K), ("cam_from_world", cam_from_world)):
        bad = ~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1)
        if bad.any():
            raise _fail(where, f"{name}[{int(np.argmax(bad))}]: not finite")
    K_t, T_t = (
        torch.from_numpy(np.ascontiguousarray(K)),
        torch.from_numpy(np.ascontiguousarray(cam_from_world)),
    )
    try:
        validate_intrinsics(K_t, field="K")
        validate_cam_from_world(T_t, field="cam_from_world")
    except ValueError:
        # Re-run view by view so the message names the offending index.
        for idx in range(K.shape[0]):
            try:
                validate_intrinsics(K_t[idx], field=f"K[{idx}]")
                validate_cam_from_world(T_t[idx], field=f"cam_from_world[{idx}]")
            except ValueError as err:
                raise _fail(where, str(err)) from None
        raise


def _check_sequences(sequences: Any, num_views: int, *, where: str) -> None:
    if sequences is None:
        return
    if not isinstance(sequences, dict):
        raise _fail(where, f"sequences: expected a dict of lists, got {type(sequences).__name__}")
    for key, seqs in sequences.items():
        try:
            k, m, _ = parse_sequence_key(key)
        except ValueError as err:
            raise _fail(where, str(err)) from None
        if not isinstance(seqs, list):
            raise _fail(where, f"sequences[{key!r}]: expected a list, got {type(seqs).__name__}")
        for idx, seq in enumerate(seqs):
            ok = isinstance(seq, (list, tuple)) and all(
                isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in seq
            )
            if not ok or len(seq) != k + m:
                raise _fail(where, f"sequences[{key!r}][{idx}]: expected {k + m} view indices, got {seq!r}")
            if len(set(seq)) != len(seq) or min(seq) < 0 or max(seq) >= num_views:
                raise _fail(
                    where,
                    f"sequences[{key!r}][{idx}]: indices must be distinct and in [0, {num_views}): {seq!r}",
                )


def _check_labels(name: Any, split: Any, units: Any, is_metric: Any, *, where: str) -> None:
    """Name, split, units and metric flag of a scene."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise _fail(where, f"name: {name!r} must be a non-empty file-name-safe string")
    if split not in SPLITS:
        raise _fail(where, f"split: {split!r} is not one of {SPLITS}")
    if units not in UNITS:
        raise _fail(where, f"units: unknown units {units!r} (expected one of {UNITS})")
    if not isinstance(is_metric, (bool, np.bool_)):
        raise _fail(where, f"is_metric: expected a bool, got {is_metric!r}")
    if units == "relative" and is_metric:
        raise _fail(where, "is_metric: units 'relative' cannot be metric")


def _check_overlap(overlap: Any, num_views: int, *, where: str) -> None:
    """Shape, dtype and values of a co-visibility matrix: in [0, 1], symmetric, unit diagonal."""
    _check_array(overlap, where=where, field="overlap", shape=(num_views, num_views), dtype=np.float32)
    ov = np.asarray(overlap)
    if not np.isfinite(ov).all() or ov.min() < 0 or ov.max() > 1:
        raise _fail(where, "overlap: values must be finite and in [0, 1]")
    if not np.allclose(ov, ov.T, atol=1e-6):
        raise _fail(where, "overlap: matrix is not symmetric")
    if not np.allclose(np.diag(ov), 1.0):
        raise _fail(where, "overlap: diagonal must be 1")


def _check_values(scene: Scene, where: dict[str, str]) -> None:
    """Value checks of the pixel arrays (chunked over views for memory-mapped arrays)."""
    for start in range(0, scene.depth.shape[0], 64):
        block = np.asarray(scene.depth[start : start + 64])
        finite = np.isfinite(block)
        if not finite.all() or (block < 0).any():
            view = start + int(np.argmax((~finite | (block < 0)).reshape(block.shape[0], -1).any(axis=1)))
            raise _fail(where["depth"], f"depth[{view}]: negative or non-finite values (invalid must be 0)")
    if scene.ldi is not None:
        for start in range(0, scene.ldi.shape[0], 16):
            block = np.asarray(scene.ldi[start : start + 16])
            if not np.isfinite(block).all() or (block < 0).any():
                raise _fail(where["ldi"], "ldi: negative or non-finite values (no surface must be 0)")


def validate_scene(scene: Scene, *, where: dict[str, str] | None = None) -> None:
    """Check every field of ``scene``; raises ValueError naming the file (``where``) and field.

    Args:
        scene: the scene to check.
        where: file label per field (``rgb``, ``depth``, ``ldi``, ``instance``, ``overlap``,
            ``json``); defaults to ``scene <name>``.
    """
    default = f"scene {scene.name!r}"
    labels = {key: default for key in ("json", "rgb", "depth", "ldi", "instance", "overlap", "valid")}
    labels.update(where or {})
    js = labels["json"]
    _check_labels(scene.name, scene.split, scene.units, scene.is_metric, where=js)
    _check_array(
        scene.images, where=labels["rgb"], field="images", shape=(None, None, None, 3), dtype=np.uint8
    )
    N, H, W, _ = scene.images.shape
    if N == 0:
        raise _fail(labels["rgb"], "images: a scene needs at least one view")
    _check_array(scene.depth, where=labels["depth"], field="depth", shape=(N, H, W), dtype=np.float32)
    _check_array(scene.valid, where=labels["valid"], field="valid", shape=(N, H, W), dtype=np.bool_)
    _check_array(scene.K, where=js, field="K", shape=(N, 3, 3), dtype=np.float64)
    _check_array(scene.cam_from_world, where=js, field="cam_from_world", shape=(N, 4, 4), dtype=np.float64)
    if scene.ldi is not None:
        _check_array(scene.ldi, where=labels["ldi"], field="ldi", shape=(N, None, H, W), dtype=np.float32)
    if scene.instance is not None:
        _check_array(
            scene.instance, where=labels["instance"], field="instance", shape=(N, H, W), dtype=np.int32
        )
    if scene.overlap is not None:
        _check_overlap(scene.overlap, N, where=labels["overlap"])
    _check_cameras(scene.K, scene.cam_from_world, where=js)
    _check_sequences(scene.sequences, N, where=js)
    try:
        json.dumps(scene.meta, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise _fail(js, f"meta: not JSON-serialisable ({err})") from None
    _check_values(scene, labels)


def _coerce(scene: Scene) -> dict[str, np.ndarray | None]:
    """Arrays as they go to disk: float dtypes normalised, depth zeroed where invalid."""
    depth = np.asarray(scene.depth)
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"scene {scene.name!r}: depth: expected a float array, got {depth.dtype}")
    depth = depth.astype(np.float32, copy=True)
    valid = scene.valid if scene.valid is not None else _derive_valid(depth)
    depth[~(np.asarray(valid, dtype=bool) & np.isfinite(depth))] = 0.0
    ldi = None if scene.ldi is None else np.nan_to_num(np.asarray(scene.ldi, dtype=np.float32), nan=0.0)
    overlap = None if scene.overlap is None else np.asarray(scene.overlap, dtype=np.float32)
    return {"depth": depth, "ldi": ldi, "overlap": overlap}


def _save_npy(path: Path, arr: np.ndarray) -> None:
    with open(path, "wb") as fh:  # a file handle: np.save would append ".npy" to a bare temp name
        np.save(fh, np.ascontiguousarray(arr), allow_pickle=False)


def _scene_json(scene: Scene, *, mesh_name: str | None, num_layers: int | None) -> dict:
    arrays = [key for key in OPTIONAL_ARRAYS if getattr(scene, key) is not None]
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "name": scene.name,
        "split": scene.split,
        "units": scene.units,
        "is_metric": bool(scene.is_metric),
        "depth_type": "z",
        "height": int(scene.images.shape[1]),
        "width": int(scene.images.shape[2]),
        "num_views": int(scene.images.shape[0]),
        "num_layers": num_layers,
        "arrays": arrays,
        "mesh_path": mesh_name,
        "K": np.asarray(scene.K, dtype=np.float64).tolist(),
        "cam_from_world": np.asarray(scene.cam_from_world, dtype=np.float64).tolist(),
        "sequences": None
        if scene.sequences is None
        else {k: [list(map(int, s)) for s in v] for k, v in scene.sequences.items()},
        "meta": scene.meta,
    }


def write_scene(scene: Scene, root: Path) -> Path:
    """Validate ``scene`` and write it to ``root/<split>/<name>/`` atomically.

    The directory is assembled under a temporary name beside its destination and renamed
    into place only when complete, so a crash never leaves a half-written scene (an existing
    scene of the same name is replaced only then). A ``mesh_path`` naming an existing file
    (absolute, relative to ``scene.scene_dir``, or relative to the working directory) is
    copied into the scene directory.

    Returns:
        The scene directory.
    """
    arrays = _coerce(scene)
    K = np.asarray(scene.K, dtype=np.float64)
    cam_from_world = np.asarray(scene.cam_from_world, dtype=np.float64)
    checked = Scene(**{**scene.__dict__, **arrays, "valid": None, "K": K, "cam_from_world": cam_from_world})
    validate_scene(checked)
    mesh_src = None
    if scene.mesh_path is not None:
        mesh_src = scene.mesh_file
        if mesh_src is None or not mesh_src.is_file():
            raise ValueError(f"scene {scene.name!r}: mesh_path: no such file {scene.mesh_path!r}")
    num_layers = None if checked.ldi is None else int(checked.ldi.shape[1])
    scene_dir = Path(root) / scene.split / scene.name
    with atomic_dir(scene_dir) as tmp:
        _save_npy(tmp / ARRAY_FILES["rgb"], checked.images)
        _save_npy(tmp / ARRAY_FILES["depth"], checked.depth)
        if checked.ldi is not None:
            _save_npy(tmp / ARRAY_FILES["ldi"], checked.ldi)
        if checked.instance is not None:
            _save_npy(tmp / ARRAY_FILES["instance"], checked.instance)
        if checked.overlap is not None:
            _save_npy(tmp / OVERLAP_FILE, checked.overlap)
        mesh_name = None
        if mesh_src is not None:
            mesh_name = mesh_src.name
            shutil.copyfile(mesh_src, tmp / mesh_name)
        doc = _scene_json(checked, mesh_name=mesh_name, num_layers=num_layers)
        (tmp / SCENE_JSON).write_text(json.dumps(doc, allow_nan=False) + "\n")
    return scene_dir


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (not a scene directory?)")
    return read_json_object(path)


def read_scene_header(scene_dir: Path) -> SceneHeader:
    """Read and validate ``scene.json`` only (cameras, sequences, metadata; no pixel arrays)."""
    scene_dir = Path(scene_dir)
    js_path = scene_dir / SCENE_JSON
    doc = _load_json(js_path)
    js = str(js_path)
    if doc.get("format") != FORMAT_NAME:
        raise _fail(js, f"format: expected {FORMAT_NAME!r}, got {doc.get('format')!r}")
    version = doc.get("format_version")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise _fail(js, f"format_version: unsupported {version!r} (this reader knows 1..{FORMAT_VERSION})")
    required = ("name", "split", "units", "is_metric", "height", "width", "num_views", "K", "cam_from_world")
    for key in required:
        if key not in doc:
            raise _fail(js, f"{key}: missing")
    _check_labels(doc["name"], doc["split"], doc["units"], doc["is_metric"], where=js)
    for key in ("height", "width", "num_views"):
        if not isinstance(doc[key], int) or doc[key] <= 0:
            raise _fail(js, f"{key}: expected a positive integer, got {doc[key]!r}")
    N = doc["num_views"]
    arrays = doc.get("arrays", [])
    if not isinstance(arrays, list) or any(a not in OPTIONAL_ARRAYS for a in arrays):
        raise _fail(js, f"arrays: expected a subset of {OPTIONAL_ARRAYS}, got {arrays!r}")
    cams = {}
    for key, shape in (("K", (N, 3, 3)), ("cam_from_world", (N, 4, 4))):
        try:
            cams[key] = np.array(doc[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise _fail(js, f"{key}: not a numeric array") from None
        _check_array(cams[key], where=js, field=key, shape=shape, dtype=np.float64)
    _check_cameras(cams["K"], cams["cam_from_world"], where=js)
    sequences = doc.get("sequences")
    _check_sequences(sequences, N, where=js)
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise _fail(js, f"meta: expected an object, got {type(meta).__name__}")
    mesh_path = doc.get("mesh_path")
    if mesh_path is not None and not isinstance(mesh_path, str):
        raise _fail(js, f"mesh_path: expected a file name, got {mesh_path!r}")
    if mesh_path is not None and not (scene_dir / mesh_path).is_file():
        raise _fail(js, f"mesh_path: file {mesh_path!r} not found in the scene directory")
    num_layers = doc.get("num_layers")
    if "ldi" in arrays and (not isinstance(num_layers, int) or num_layers <= 0):
        raise _fail(js, f"num_layers: expected a positive integer with an ldi array, got {num_layers!r}")
    return SceneHeader(
        scene_dir=scene_dir,
        name=doc["name"],
        split=doc["split"],
        units=doc["units"],
        is_metric=doc["is_metric"],
        height=doc["height"],
        width=doc["width"],
        num_views=N,
        num_layers=num_layers if "ldi" in arrays else None,
        arrays=tuple(arrays),
        K=cams["K"],
        cam_from_world=cams["cam_from_world"],
        mesh_path=mesh_path,
        sequences=sequences,
        meta=meta,
    )


def _load_npy(path: Path, *, mmap: bool) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing")
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except Exception as err:  # numpy raises many types for a damaged header (it parses it as Python)
        raise ValueError(f"{path}: not a readable .npy array ({err})") from None


@dataclass(frozen=True, kw_only=True)
class SceneArrays:
    """A scene's pixel arrays, opened (memory-mapped) and checked for shape and dtype only.

    Shapes:
        images [N, H, W, 3] uint8, depth [N, H, W] float32, ldi [N, L, H, W] float32 or None,
        instance [N, H, W] int32 or None, overlap [N, N] float32 or None.
    """

    images: np.ndarray
    depth: np.ndarray
    ldi: np.ndarray | None
    instance: np.ndarray | None
    overlap: np.ndarray | None


def _file_labels(scene_dir: Path) -> dict[str, str]:
    where = {key: str(scene_dir / name) for key, name in ARRAY_FILES.items()}
    where.update(json=str(scene_dir / SCENE_JSON), overlap=str(scene_dir / OVERLAP_FILE))
    where["valid"] = where["depth"]
    return where


def open_scene_arrays(
    header: SceneHeader, *, mmap: bool = True, load_ldi: bool = True, load_overlap: bool = True
) -> SceneArrays:
    """Open the arrays a validated header declares, checking their shapes and dtypes.

    ``load_overlap=False`` leaves ``overlap.npy`` unread (``overlap`` None), e.g. to rebuild it.

    Values are not scanned (use :func:`read_scene` for the full check); datasets use this on
    their hot path and validate each sample instead.
    """
    d = header.scene_dir
    where = _file_labels(d)
    N, H, W = header.num_views, header.height, header.width
    images = _load_npy(d / ARRAY_FILES["rgb"], mmap=mmap)
    _check_array(images, where=where["rgb"], field="images", shape=(N, H, W, 3), dtype=np.uint8)
    depth = _load_npy(d / ARRAY_FILES["depth"], mmap=mmap)
    _check_array(depth, where=where["depth"], field="depth", shape=(N, H, W), dtype=np.float32)
    ldi = instance = overlap = None
    if "ldi" in header.arrays and load_ldi:
        ldi = _load_npy(d / ARRAY_FILES["ldi"], mmap=mmap)
        shape = (N, header.num_layers, H, W)
        _check_array(ldi, where=where["ldi"], field="ldi", shape=shape, dtype=np.float32)
    if "instance" in header.arrays:
        instance = _load_npy(d / ARRAY_FILES["instance"], mmap=mmap)
        _check_array(instance, where=where["instance"], field="instance", shape=(N, H, W), dtype=np.int32)
    if "overlap" in header.arrays and load_overlap:
        overlap = _load_npy(d / OVERLAP_FILE, mmap=False)  # small; checked in full
        _check_overlap(overlap, N, where=where["overlap"])
    return SceneArrays(images=images, depth=depth, ldi=ldi, instance=instance, overlap=overlap)


def read_scene(
    scene_dir: Path, *, mmap: bool = True, load_ldi: bool = True, load_overlap: bool = True
) -> Scene:
    """Read one scene directory and validate everything, naming the file and field on error.

    Args:
        scene_dir: a directory written by :func:`write_scene`.
        mmap: memory-map the arrays (read-only) instead of loading them.
        load_ldi: load ``ldi.npy`` when present (``ldi`` stays None otherwise).
        load_overlap: load ``overlap.npy`` when declared (``overlap`` stays None otherwise).

    Raises:
        FileNotFoundError: a declared file is missing.
        ValueError: a field is malformed; the message starts with the file path.
    """
    header = read_scene_header(scene_dir)
    arrays = open_scene_arrays(header, mmap=mmap, load_ldi=load_ldi, load_overlap=load_overlap)
    scene = Scene(
        name=header.name,
        split=header.split,  # type: ignore[arg-type]
        images=arrays.images,
        depth=arrays.depth,
        K=header.K,
        cam_from_world=header.cam_from_world,
        units=header.units,  # type: ignore[arg-type]
        is_metric=header.is_metric,
        ldi=arrays.ldi,
        instance=arrays.instance,
        mesh_path=header.mesh_path,
        overlap=arrays.overlap,
        sequences=header.sequences,
        meta=header.meta,
        scene_dir=header.scene_dir,
    )
    validate_scene(scene, where=_file_labels(header.scene_dir))
    return scene


def update_scene(
    scene_dir: Path,
    *,
    overlap: np.ndarray | None = None,
    sequences: dict[str, list[list[int]]] | None = None,
    meta: dict | None = None,
) -> None:
    """Add or replace a scene's overlap matrix, sequences and/or meta, each file atomically.

    ``overlap.npy`` is written before ``scene.json`` declares it, so a crash in between
    leaves the old, consistent scene. ``sequences`` replaces the stored dict; ``meta`` is
    merged into the stored one (top-level keys).

    Shapes:
        overlap [N, N] float32.
    """
    header = read_scene_header(scene_dir)
    d = header.scene_dir
    js = str(d / SCENE_JSON)
    doc = _load_json(d / SCENE_JSON)
    if overlap is not None:
        overlap = np.asarray(overlap, dtype=np.float32)
        _check_overlap(overlap, header.num_views, where=str(d / OVERLAP_FILE))
        with atomic_path(d / OVERLAP_FILE) as tmp:
            _save_npy(tmp, overlap)
        doc["arrays"] = [a for a in OPTIONAL_ARRAYS if a in doc.get("arrays", []) or a == "overlap"]
    if sequences is not None:
        sequences = {k: [list(map(int, s)) for s in v] for k, v in sequences.items()}
        _check_sequences(sequences, header.num_views, where=js)
        doc["sequences"] = sequences
    if meta is not None:
        doc["meta"] = {**doc.get("meta", {}), **meta}
        try:
            json.dumps(doc["meta"], allow_nan=False)
        except (TypeError, ValueError) as err:
            raise _fail(js, f"meta: not JSON-serialisable ({err})") from None
    write_json_atomic(d / SCENE_JSON, doc)


def list_scenes(root: Path, split: str | None = None) -> list[Path]:
    """Scene directories under ``root/<split>/`` (all splits when ``split`` is None), sorted.

    Hidden entries (temporary directories of an unfinished write) are skipped.
    """
    root = Path(root)
    if split is not None and split not in SPLITS:
        raise ValueError(f"split: {split!r} is not one of {SPLITS}")
    splits = SPLITS if split is None else (split,)
    found: list[Path] = []
    for name in splits:
        split_dir = root / name
        if not split_dir.is_dir():
            continue
        for child in sorted(split_dir.iterdir()):
            if not child.name.startswith(".") and (child / SCENE_JSON).is_file():
                found.append(child)
    return found
