"""The adapter base class and the helpers every dataset adapter shares.

An adapter turns one dataset's native layout into :class:`z3d.data.scene.Scene` objects. It
implements two small methods, :meth:`Adapter.list_scenes` (which raw scenes a split holds) and
:meth:`Adapter.list_views` (the views of one scene, each with a lazy loader returning a
:class:`View` at native resolution with z-depth in the adapter's units, invalid pixels 0 and
OpenCV cameras). Everything else happens once, here: even view subsampling, pose
re-orthonormalisation, crop + resize with the matching change of ``K``, stacking and metadata.

Conventions (project-wide, OpenCV): camera x right, y down, z forward; ``K`` in pixels with
integer pixel centres (a centred principal point is ``((W-1)/2, (H-1)/2)``); ``cam_from_world``
maps world points to camera points; depth is z-depth.
"""

from __future__ import annotations

import abc
import json
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from PIL import Image

from z3d.data.scene import Scene

Split = Literal["train", "test", "ood"]
Units = Literal["m", "mm", "relative"]

# Rotations read from text files carry a few digits only; anything further than this from a
# rotation is a broken file rather than rounding, and is rejected instead of being projected.
_MAX_ROTATION_ERROR = 1e-2
# OpenGL / Blender / Habitat camera axes (x right, y up, z backward) to OpenCV, as a column flip.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class SkipScene(ValueError):
    """A raw scene that cannot be expressed in the common format (``convert_dataset`` warns, goes on)."""


@dataclass(kw_only=True)
class View:
    """One posed RGB-D view at native resolution, as an adapter reads it.

    Shapes:
        image [H, W, 3] uint8 RGB; depth [H, W] float32 z-depth in the adapter's units, 0 =
        invalid; K [3, 3] float64 (OpenCV pixels); cam_from_world [4, 4] float64 (OpenCV).
    """

    name: str
    image: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    source: str  # the file the view comes from (its image), for error messages
    depth_source: str | None = None  # the depth file, when it is another one


@dataclass(frozen=True, kw_only=True)
class ViewRecord:
    """A view of a raw scene that has not been read yet: ``load()`` reads it."""

    name: str
    load: Callable[[], View]
    size: tuple[int, int] | None = None  # native (H, W), where the adapter knows it without loading


@dataclass(frozen=True, kw_only=True)
class AdapterInfo:
    """Static facts about a dataset, copied into every scene's ``meta``."""

    dataset: str
    units: Units
    is_metric: bool
    licence: str
    default_split: Split  # where the paper uses the dataset: train, or the out-of-domain test
    notes: tuple[str, ...] = field(default_factory=tuple)


class Adapter(abc.ABC):
    """Reads one dataset's native layout into common-format scenes.

    Subclasses set ``info`` and implement :meth:`list_scenes` and :meth:`list_views`.
    """

    info: ClassVar[AdapterInfo]

    @abc.abstractmethod
    def list_scenes(self, src: Path, *, split: Split) -> list[str]:
        """Raw scene ids under ``src`` that belong to ``split`` (sorted, stable)."""

    @abc.abstractmethod
    def list_views(self, src: Path, scene_id: str) -> list[ViewRecord]:
        """The views of one raw scene in a stable order, each with a lazy loader."""

    def scene_meta(self, src: Path, scene_id: str) -> dict[str, Any]:
        """Extra per-scene metadata (JSON-serialisable); none by default."""
        return {}

    def scene_name(self, scene_id: str) -> str:
        """The common-format scene name: dataset prefix plus the raw id made file-name safe."""
        safe = "".join(c if (c.isascii() and c.isalnum()) or c in "-." else "_" for c in scene_id)
        return f"{self.info.dataset}_{safe.strip('._') or 'scene'}"

    def load_scene(
        self,
        src: Path,
        scene_id: str,
        *,
        split: Split,
        max_views: int | None = None,
        resolution: tuple[int, int] | None = None,
    ) -> Scene:
        """Read one raw scene into a :class:`Scene`, one view at a time.

        Args:
            src: Root of the raw dataset.
            scene_id: One of :meth:`list_scenes`.
            split: Split the scene is written to.
            max_views: Keep at most this many views, evenly spaced over the scene's order.
            resolution: Output ``(H, W)``; views are centre-cropped to its aspect ratio, then
                resized (area filter for RGB, nearest for depth) with ``K`` changed to match.
                ``None`` keeps the native size: the most common one where the adapter knows
                sizes up front (else the first view's); views of the other orientation are
                dropped (listed in ``meta["dropped_views"]``), others crop-resized to it.

        Returns:
            The scene (not yet written).

        Raises:
            SkipScene: the raw scene has no usable views.
            FileNotFoundError / ValueError: a raw file is missing or malformed (named).
        """
        src = Path(src)
        records = self.list_views(src, scene_id)
        records = [records[i] for i in even_subsample(len(records), max_views)]
        if not records:
            raise SkipScene(f"{src / scene_id}: no usable views")
        size = _output_size(records, resolution)
        stack: _ViewStack | None = None
        dropped: list[str] = []
        for record in records:
            view = checked_view(record.load())
            size = size or view.depth.shape
            if resolution is None and _is_portrait(view.depth.shape) != _is_portrait(size):
                dropped.append(view.name)
                continue
            stack = stack or _ViewStack(len(records), size)
            stack.append(resize_view(view, size))
        if stack is None:
            raise SkipScene(f"{src / scene_id}: no view has the scene's orientation")
        meta = {
            "dataset": self.info.dataset,
            "scene_id": scene_id,
            "source": str(src),
            "licence": self.info.licence,
            "view_names": stack.names,
            "notes": list(self.info.notes),
            **self.scene_meta(src, scene_id),
        }
        if dropped:
            meta["dropped_views"] = dropped
        n = len(stack.names)
        return Scene(
            name=self.scene_name(scene_id),
            split=split,
            images=stack.images[:n],
            depth=stack.depth[:n],
            K=stack.K[:n],
            cam_from_world=stack.cam_from_world[:n],
            units=self.info.units,
            is_metric=self.info.is_metric,
            meta=meta,
        )


# --------------------------------------------------------------------------- view handling


class _ViewStack:
    """Preallocated per-scene arrays filled view by view (no list-then-stack copy).

    Shapes:
        images [N, H, W, 3] uint8, depth [N, H, W] float32, K [N, 3, 3], cam_from_world [N, 4, 4].
    """

    def __init__(self, capacity: int, size: tuple[int, int]) -> None:
        H, W = size
        self.images = np.empty((capacity, H, W, 3), dtype=np.uint8)
        self.depth = np.empty((capacity, H, W), dtype=np.float32)
        self.K = np.empty((capacity, 3, 3), dtype=np.float64)
        self.cam_from_world = np.empty((capacity, 4, 4), dtype=np.float64)
        self.names: list[str] = []

    def append(self, view: View) -> None:
        i = len(self.names)
        self.images[i], self.depth[i], self.K[i], self.cam_from_world[i] = (
            view.image, view.depth, view.K, view.cam_from_world,
        )  # fmt: skip
        self.names.append(view.name)


def even_subsample(num: int, max_num: int | None) -> list[int]:
    """``max_num`` indices spread evenly over ``range(num)`` (all of them when it fits)."""
    if max_num is not None and max_num <= 0:
        raise ValueError(f"max_views: must be positive, got {max_num}")
    if max_num is None or max_num >= num:
        return list(range(num))
    return [int(i) for i in np.round(np.linspace(0, num - 1, max_num)).astype(int)]


def _is_portrait(size: tuple[int, ...]) -> bool:
    return size[0] > size[1]


def _output_size(records: list[ViewRecord], resolution: tuple[int, int] | None) -> tuple[int, int] | None:
    """The requested size, else the most common size hint (``None``: take the first view's)."""
    if resolution is not None:
        H, W = (int(x) for x in resolution)
        if H <= 0 or W <= 0:
            raise ValueError(f"resolution: expected positive (H, W), got {resolution}")
        return H, W
    sizes = Counter(r.size for r in records if r.size is not None)
    return max(sizes, key=lambda s: (sizes[s], s)) if sizes else None


def checked_view(view: View) -> View:
    """Check shapes and dtypes, zero non-finite depth, make the pose exactly rigid.

    Raises:
        ValueError: naming ``view.source`` and the field.
    """
    where = view.source
    image = np.asarray(view.image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{where}: image: expected [H, W, 3] uint8, got {image.shape} {image.dtype}")
    depth = np.asarray(view.depth, dtype=np.float32)
    if depth.shape != image.shape[:2]:
        raise ValueError(
            f"{view.depth_source or where}: depth: shape {depth.shape} does not match the image's "
            f"{image.shape[:2]} ({where})"
        )
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    K = np.asarray(view.K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(
            f"{where}: K: expected finite [3, 3] intrinsics with positive focal lengths, got {K}"
        )
    pose = rigid_transform(
        np.asarray(view.cam_from_world, dtype=np.float64), where=where, field="cam_from_world"
    )
    return View(
        name=view.name, image=image, depth=depth, K=K, cam_from_world=pose, source=where,
        depth_source=view.depth_source,
    )  # fmt: skip


def rigid_transform(T: np.ndarray, *, where: str, field: str) -> np.ndarray:
    """Return ``T`` as a 4x4 rigid transform with its rotation projected exactly onto SO(3).

    Raises:
        ValueError: ``T`` is not finite, not 3x4/4x4, or its rotation is off by more than
            rounding (naming ``where`` and ``field``).

    Shapes:
        T: [3, 4] or [4, 4] -> [4, 4].
    """
    if T.shape not in ((3, 4), (4, 4)) or not np.isfinite(T).all():
        raise ValueError(f"{where}: {field}: expected a finite 3x4 or 4x4 matrix, got shape {T.shape}")
    if T.shape == (4, 4) and np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        raise ValueError(f"{where}: {field}: last row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    U, _, Vt = np.linalg.svd(R)
    R_fit = U @ Vt
    if np.linalg.det(R_fit) < 0 or np.abs(R - R_fit).max() > _MAX_ROTATION_ERROR:
        raise ValueError(f"{where}: {field}: rotation part is not a proper rotation:\n{R}")
    out = np.eye(4)
    out[:3, :3] = R_fit
    out[:3, 3] = T[:3, 3]
    return out


def resize_view(view: View, size: tuple[int, int]) -> View:
    """Centre-crop ``view`` to the aspect ratio of ``size`` and resize it to ``size`` = (H, W).

    RGB uses PIL's area-aware filters; depth takes the source pixel under each output pixel
    centre (nearest, never mixing depths across edges). With pixel centres at integers,
    ``u' = (u + 0.5) * s - 0.5``, so ``fx' = s fx`` and ``cx' = (cx - x0 + 0.5) s - 0.5``.

    Shapes:
        view.image [h, w, 3], view.depth [h, w] -> [H, W, 3], [H, W].
    """
    H, W = size
    h, w = view.depth.shape
    if (h, w) == (H, W):
        return view
    # Largest centred crop with the target aspect ratio.
    crop_w, crop_h = (w, round(w * H / W)) if w * H <= h * W else (round(h * W / H), h)
    x0, y0 = (w - crop_w) // 2, (h - crop_h) // 2
    image = view.image[y0 : y0 + crop_h, x0 : x0 + crop_w]
    depth = view.depth[y0 : y0 + crop_h, x0 : x0 + crop_w]
    sx, sy = W / crop_w, H / crop_h
    filt = Image.Resampling.BOX if (sx < 1 and sy < 1) else Image.Resampling.BILINEAR
    image = np.asarray(Image.fromarray(np.ascontiguousarray(image)).resize((W, H), resample=filt))
    cols = np.minimum(((np.arange(W) + 0.5) / sx).astype(int), crop_w - 1)
    rows = np.minimum(((np.arange(H) + 0.5) / sy).astype(int), crop_h - 1)
    depth = depth[rows[:, None], cols[None, :]]  # [H, W]
    K = view.K.copy()
    K[0, :] *= sx
    K[1, :] *= sy
    K[0, 2] = (view.K[0, 2] - x0 + 0.5) * sx - 0.5
    K[1, 2] = (view.K[1, 2] - y0 + 0.5) * sy - 0.5
    return View(
        name=view.name, image=image, depth=np.ascontiguousarray(depth), K=K,
        cam_from_world=view.cam_from_world, source=view.source, depth_source=view.depth_source,
    )  # fmt: skip


# --------------------------------------------------------------------------- camera helpers


def pinhole_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The 3x3 intrinsic matrix (OpenCV pixel convention). Shapes: -> [3, 3]."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def centred_K_from_fov(width: int, height: int, fov_x: float) -> np.ndarray:
    """Square pixels, centred principal point, horizontal field of view ``fov_x`` (radians).

    Shapes:
        -> [3, 3].
    """
    f = (width / 2.0) / np.tan(fov_x / 2.0)
    return pinhole_K(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def world_from_cam_opengl_to_opencv(world_from_cam_gl: np.ndarray) -> np.ndarray:
    """Re-express a camera-to-world pose with OpenGL camera axes (y up, z back) in OpenCV axes.

    Shapes:
        world_from_cam_gl: [4, 4] -> [4, 4].
    """
    return world_from_cam_gl @ _GL_TO_CV


def pose_from_rotation_translation(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble ``[R | t]`` as a 4x4 matrix. Shapes: R [3, 3], t [3] -> [4, 4]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_pose(T: np.ndarray, *, where: str, field: str = "world_from_cam") -> np.ndarray:
    """Check ``T`` is rigid (see :func:`rigid_transform`) and invert it in closed form.

    Shapes:
        T: [3, 4] or [4, 4] -> [4, 4].
    """
    T = rigid_transform(np.asarray(T, dtype=np.float64), where=where, field=field)
    R = T[:3, :3]
    return pose_from_rotation_translation(R.T, -R.T @ T[:3, 3])


def rotation_from_quaternion_wxyz(q: np.ndarray | list[float]) -> np.ndarray:
    """Rotation matrix of a (normalised here) quaternion ``(w, x, y, z)``. Shapes: [4] -> [3, 3]."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def ray_lengths(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """``||K^-1 [u, v, 1]||`` per pixel centre: Euclidean distance = z-depth times this.

    Shapes:
        K: [3, 3] -> [H, W].
    """
    import torch

    from z3d.geometry.projection import unproject_depth

    ones = torch.ones(height, width, dtype=torch.float64)
    rays = unproject_depth(ones, torch.from_numpy(np.asarray(K, dtype=np.float64)))  # [H, W, 3], z = 1
    return rays.norm(dim=-1).numpy()


def clean_depth(
    depth: np.ndarray, *, min_depth: float | None = None, max_depth: float | None = None
) -> np.ndarray:
    """Depth as float32 with non-finite, non-positive and out-of-range values set to 0.

    Shapes:
        depth: [H, W] -> [H, W].
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    if min_depth is not None:
        valid &= depth >= min_depth
    if max_depth is not None:
        valid &= depth <= max_depth
    return np.where(valid, depth, 0.0).astype(np.float32)


# --------------------------------------------------------------------------- file readers


def scene_dirs_holding(
    src: Path, *, files: Sequence[str] = (), dirs: Sequence[str] = (), pattern: str = "*"
) -> list[str]:
    """Names of the directories under ``src`` matching ``pattern`` that hold all ``files`` and ``dirs``, sorted."""
    return sorted(
        p.name
        for p in src.glob(pattern)
        if all((p / f).is_file() for f in files) and all((p / d).is_dir() for d in dirs)
    )


def require_file(path: Path) -> Path:
    """Return ``path`` if it is a file, else raise ``FileNotFoundError`` naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing")
    return path


def read_rgb(path: Path) -> np.ndarray:
    """An 8-bit RGB image (grey or RGBA converted). Shapes: -> [H, W, 3] uint8."""
    require_file(path)
    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except OSError as err:
        raise ValueError(f"{path}: not a readable image ({err})") from None


def read_png16(path: Path) -> np.ndarray:
    """A single-channel 16-bit PNG as raw integers. Shapes: -> [H, W] uint16.

    Raises:
        ValueError: the file is not a single-channel 16-bit image (naming it).
    """
    require_file(path)
    try:
        with Image.open(path) as img:
            mode = img.mode
            arr = np.asarray(img)
    except OSError as err:
        raise ValueError(f"{path}: not a readable image ({err})") from None
    if mode not in ("I;16", "I;16B", "I;16L", "I") or arr.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel 16-bit depth PNG, got mode {mode!r}")
    if arr.dtype != np.uint16:
        if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
            raise ValueError(f"{path}: values outside the 16-bit range")
        arr = arr.astype(np.uint16)
    return arr


def read_npy(path: Path, *, ndim: int) -> np.ndarray:
    """A numeric ``.npy`` array of rank ``ndim`` (no pickles)."""
    require_file(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises many types for a damaged header (it parses it as Python)
        raise ValueError(f"{path}: not a readable .npy array ({err})") from None
    if arr.ndim != ndim or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{path}: expected a numeric array of rank {ndim}, got {arr.shape} {arr.dtype}")
    return arr


def read_h5(path: Path, key: str) -> np.ndarray:
    """Dataset ``key`` of an HDF5 file (needs the optional ``h5py`` package)."""
    require_file(path)
    try:
        import h5py
    except ModuleNotFoundError:
        raise ModuleNotFoundError(f"{path}: reading HDF5 needs h5py (pip install h5py)") from None
    try:
        with h5py.File(path, "r") as fh:
            if key not in fh:
                raise ValueError(f"{path}: no dataset {key!r} (found {sorted(fh.keys())})")
            return np.asarray(fh[key])
    except OSError as err:
        raise ValueError(f"{path}: not a readable HDF5 file ({err})") from None


def read_exr(path: Path) -> np.ndarray:
    """A single-channel (or first of Y/Z/R/depth) EXR image as float32 (needs ``OpenEXR``).

    Shapes:
        -> [H, W] float32.
    """
    require_file(path)
    try:
        import OpenEXR
    except ModuleNotFoundError:
        raise ModuleNotFoundError(f"{path}: reading EXR needs OpenEXR >= 3 (pip install openexr)") from None
    try:
        channels = OpenEXR.File(str(path)).channels()
    except Exception as err:  # OpenEXR raises plain Exceptions for corrupt files
        raise ValueError(f"{path}: not a readable EXR file ({err})") from None
    for name in ("Y", "Z", "R", "depth", *sorted(channels)):
        if name in channels:
            pixels = np.asarray(channels[name].pixels, dtype=np.float32)
            if pixels.ndim == 3:  # an interleaved RGB(A) channel group: take the first component
                pixels = pixels[..., 0]
            return pixels
    raise ValueError(f"{path}: EXR file has no channels")


def read_json(path: Path) -> Any:
    """Parsed JSON, with errors naming the file."""
    require_file(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None


def read_matrix_rows(path: Path, *, columns: int) -> np.ndarray:
    """A whitespace-separated numeric text table with ``columns`` columns (``nan`` allowed).

    Shapes:
        -> [rows, columns] float64.
    """
    require_file(path)
    rows = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            raise ValueError(f"{path}: line {line_no}: not numeric: {line.strip()!r}") from None
        if len(values) != columns:
            raise ValueError(f"{path}: line {line_no}: expected {columns} numbers, got {len(values)}")
        rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no numeric rows")
    return np.asarray(rows, dtype=np.float64)


def expect_image_size(arr: np.ndarray, size: tuple[int, int], *, path: Path, what: str) -> None:
    """Raise ``ValueError`` naming ``path`` unless ``arr`` is ``size`` = (H, W) pixels."""
    if tuple(arr.shape[:2]) != tuple(size):
        raise ValueError(
            f"{path}: {what}: expected {size[0]}x{size[1]} (HxW) pixels, got {arr.shape[0]}x{arr.shape[1]}"
        )


def raw_partition(split: Split) -> Literal["train", "test"]:
    """The partition of a dataset's own split file that an output split reads."""
    return "train" if split == "train" else "test"
