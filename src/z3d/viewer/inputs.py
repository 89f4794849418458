"""What the viewer shows: posed source images, cameras to snap to, and ground truth where known.

Two ways in, both validated before any model work (errors name the file and field):

- a z3d scene directory (:mod:`z3d.data.scene`): the sources are the first mined sequence's
  source views (``2to4`` first, then ``1to1``; views 0 and 1 when the scene has none) or the
  ``source_views`` given; every other view is a ground-truth camera with its depth;
- the inputs of ``z3d predict`` (source images + a targets file), read by the CLI with the same
  parser and handed over as :class:`ViewerInputs`; the targets are cameras without ground truth.

Cameras are OpenCV ``cam_from_world`` (world -> camera), ``K`` in pixels of the original image
(integer pixel centres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = ["NamedCamera", "ViewerInputs", "default_scene_dir", "inputs_from_scene"]


@dataclass(frozen=True, kw_only=True)
class NamedCamera:
    """A camera the virtual camera can snap to, with its ground-truth depth when known.

    Shapes:
        cam_from_world [4, 4] (OpenCV), K [3, 3] (pixels), depth [H, W] float32 (0 = invalid).
    """

    name: str
    cam_from_world: np.ndarray
    K: np.ndarray
    depth: np.ndarray | None = None

    @property
    def has_gt(self) -> bool:
        return self.depth is not None


@dataclass(frozen=True, kw_only=True)
class ViewerInputs:
    """Everything the viewer needs about the scene (no model).

    Attributes:
        name: shown in the viewer's title.
        images: the source images (source 0 first), one size.
        image_names: a file name per source (used when a saved camera lists its sources).
        source_cam_from_world: the sources' poses; None: targets are in source 0's frame and the
            viewer places the sources with the 3DFM's own cameras.
        source_K: the sources' intrinsics (pixels), None when unknown (the 3DFM's are used).
        cameras: cameras to snap to (the first is the virtual camera's start).
        metric_scale: source 0's median depth in the scene's units, when known (sets Z3D's scale).
        units: the depth units, for the panels' scale bars.
        source_views: the sources' view indices in the scene (None for image inputs).
        scene_dir: the scene directory (None for image inputs).

    Shapes:
        source_cam_from_world [S_src, 4, 4]; source_K [S_src, 3, 3].
    """

    name: str
    images: tuple[Image.Image, ...]
    image_names: tuple[str, ...]
    source_cam_from_world: np.ndarray | None
    source_K: np.ndarray | None
    cameras: tuple[NamedCamera, ...]
    metric_scale: float | None = None
    units: str = ""
    source_views: tuple[int, ...] | None = None
    scene_dir: Path | None = None

    def __post_init__(self) -> None:
        if not self.images:
            raise ValueError(f"{self.name}: no source images")
        if not self.cameras:
            raise ValueError(f"{self.name}: no camera to start the virtual camera from")

    @property
    def image_size(self) -> tuple[int, int]:
        """``(W, H)`` of the source images."""
        return self.images[0].size

    @property
    def num_sources(self) -> int:
        return len(self.images)


def default_scene_dir() -> Path:
    """The first bundled demo room (``z3d view`` with no argument)."""
    from z3d.data.scene import list_scenes
    from z3d.zoo import bundled_path

    root = bundled_path("toy") / "scenes"
    scenes = list_scenes(root, "test") if root.is_dir() else []
    if not scenes:
        raise FileNotFoundError(
            f"{root}: the bundled demo rooms are not installed here; pass a scene directory"
        )
    return scenes[0]


def _pick_views(sequences: dict | None, num_views: int) -> tuple[list[int], list[int]]:
    """``(sources, first targets)`` of the first mined sequence, ``2to4`` before ``1to1``."""
    from z3d.data.scene import parse_sequence_key

    for wanted in (2, 1):
        for key, seqs in sorted((sequences or {}).items()):
            k, _m, _bucket = parse_sequence_key(key)
            if k == wanted and seqs:
                return list(seqs[0][:k]), list(seqs[0][k:])
    sources = [0, 1] if num_views > 2 else [0]
    return sources, [v for v in range(num_views) if v not in sources][:1]


def inputs_from_scene(scene_dir: str | Path, *, source_views: Sequence[int] | None = None) -> ViewerInputs:
    """Read a z3d scene directory into :class:`ViewerInputs`.

    Args:
        scene_dir: a directory with ``scene.json`` (:func:`z3d.data.scene.read_scene`).
        source_views: view indices to use as sources (default: the first mined sequence's).

    Raises:
        FileNotFoundError / ValueError: naming the file and field.
    """
    from z3d.data.scene import SCENE_JSON, read_scene

    scene_dir = Path(scene_dir)
    if not (scene_dir / SCENE_JSON).is_file():
        raise FileNotFoundError(f"{scene_dir / SCENE_JSON}: not found (not a z3d scene directory)")
    scene = read_scene(scene_dir, mmap=True, load_ldi=False)
    n = scene.num_views
    if source_views is None:
        sources, first_targets = _pick_views(scene.sequences, n)
    else:
        sources = [int(v) for v in source_views]
        bad = [v for v in sources if not 0 <= v < n]
        if bad or len(set(sources)) != len(sources) or not sources:
            raise ValueError(f"--sources: {list(source_views)} must be distinct view indices in [0, {n})")
        first_targets = []
    others = [v for v in range(n) if v not in sources]
    order = [v for v in first_targets if v in others] + [v for v in others if v not in first_targets]
    images = tuple(Image.fromarray(np.asarray(scene.images[v])) for v in sources)
    depth0 = np.asarray(scene.depth[sources[0]])
    valid0 = np.isfinite(depth0) & (depth0 > 0)
    cameras = tuple(
        NamedCamera(
            name=f"view {v:03d}",
            cam_from_world=np.asarray(scene.cam_from_world[v], dtype=np.float64),
            K=np.asarray(scene.K[v], dtype=np.float64),
            depth=np.asarray(scene.depth[v], dtype=np.float32),
        )
        for v in order
    )
    if not cameras:  # a scene of sources only: start at source 0
        cameras = (
            NamedCamera(
                name=f"view {sources[0]:03d}",
                cam_from_world=np.asarray(scene.cam_from_world[sources[0]], dtype=np.float64),
                K=np.asarray(scene.K[sources[0]], dtype=np.float64),
                depth=depth0.astype(np.float32),
            ),
        )
    return ViewerInputs(
        name=scene.name,
        images=images,
        image_names=tuple(f"source_{i}_view_{v:03d}.png" for i, v in enumerate(sources)),
        source_cam_from_world=np.asarray(scene.cam_from_world[sources], dtype=np.float64),
        source_K=np.asarray(scene.K[sources], dtype=np.float64),
        cameras=cameras,
        metric_scale=float(np.median(depth0[valid0])) if valid0.any() else None,
        units=scene.units if scene.units != "relative" else "",
        source_views=tuple(sources),
        scene_dir=scene_dir,
    )
