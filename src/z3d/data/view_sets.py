"""View sets of one scene, normalised to their first camera: the input of 3DFM training and evaluation.

:class:`ViewSetDataset` draws an anchor view and views that overlap it; :func:`normalize_to_first_view`
re-expresses a batch of them in the first camera's frame at unit mean point distance (VGGT.md §6).
The backbone trainer (:mod:`z3d.train.backbone_task`) and the backbone evaluation
(:mod:`z3d.eval.backbone`) both read their data through these two.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from z3d.data.sample import Views
from z3d.data.scene import list_scenes, open_scene_arrays, read_scene_header
from z3d.geometry.cameras import invert_rigid
from z3d.geometry.pose_encoding import extri_intri_to_pose_encoding
from z3d.geometry.projection import unproject_depth

__all__ = ["BackboneBatch", "ViewSetDataset", "normalize_to_first_view"]


class ViewSetDataset(Dataset):
    """Sets of ``num_views`` overlapping views of one scene: an anchor view, then views that see
    part of what it sees (co-visibility from the scene's ``overlap.npy``, ``z3d data mine``).

    Item ``i`` uses ``np.random.default_rng((seed, i))``. Without ``length`` there is one item per
    (scene, anchor view), in order; with ``length`` each item draws its scene and anchor too.
    The other views are drawn among those whose overlap with the anchor lies in
    ``overlap_range``; when too few do, the best-overlapping views fill the set.

    Args:
        root: dataset root holding ``<split>/<scene>/`` directories.
        split: ``"train"``, ``"test"`` or ``"ood"``.
        num_views: views per item (anchor included).
        overlap_range: ``[lo, hi)`` co-visibility with the anchor.
        seed: base seed of the per-item generators.
        length: items per epoch (None: one per scene view).

    Shapes:
        each item: Views with S = num_views (unbatched).
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        *,
        num_views: int,
        overlap_range: tuple[float, float] = (0.1, 0.95),
        seed: int = 0,
        length: int | None = None,
    ) -> None:
        if num_views < 1:
            raise ValueError(f"num_views: must be >= 1, got {num_views}")
        if length is not None and length < 1:
            raise ValueError(f"length: must be positive, got {length}")
        if not 0.0 <= overlap_range[0] < overlap_range[1] <= 1.0:
            raise ValueError(f"overlap_range: need 0 <= lo < hi <= 1, got {overlap_range}")
        self.root, self.split = Path(root), split
        self.num_views, self.overlap_range = num_views, overlap_range
        self.seed, self.length = seed, length
        scene_dirs = list_scenes(self.root, split)
        if not scene_dirs:
            raise FileNotFoundError(f"{self.root / split}: no scenes found")
        self.headers = [read_scene_header(d) for d in scene_dirs]
        for header in self.headers:
            if "overlap" not in header.arrays:
                raise ValueError(
                    f"{header.scene_dir}: no overlap.npy; run `z3d data mine --root {self.root}`"
                )
            if header.num_views < num_views:
                raise ValueError(f"{header.scene_dir}: {header.num_views} views < num_views={num_views}")
        counts = np.asarray([h.num_views for h in self.headers])
        self._offsets = np.concatenate([[0], np.cumsum(counts)])  # flat (scene, view) index
        self._arrays: dict[int, Any] = {}

    def __len__(self) -> int:
        return int(self.length if self.length is not None else self._offsets[-1])

    @property
    def scene_offsets(self) -> np.ndarray:
        """Flat index of each scene's first view (and the total at the end): ``[num_scenes + 1]``."""
        return self._offsets.copy()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_arrays"] = {}  # memory maps are reopened per process
        return state

    def _scene_arrays(self, scene_idx: int):
        if scene_idx not in self._arrays:
            self._arrays[scene_idx] = open_scene_arrays(self.headers[scene_idx], mmap=True, load_ldi=False)
        return self._arrays[scene_idx]

    def _pick_views(self, overlap: np.ndarray, anchor: int, rng: np.random.Generator) -> list[int]:
        lo, hi = self.overlap_range
        others = np.asarray([j for j in range(len(overlap)) if j != anchor])
        scores = overlap[anchor, others]
        pool = others[(scores >= lo) & (scores < hi)]
        need = self.num_views - 1
        if len(pool) < need:  # fill with the best-overlapping views
            pool = others[np.argsort(-scores, kind="stable")[:need]]
        return [anchor, *rng.choice(pool, size=need, replace=False).tolist()]

    def __getitem__(self, index: int) -> Views:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        rng = np.random.default_rng((self.seed, index))
        flat = int(rng.integers(self._offsets[-1])) if self.length is not None else index
        scene_idx = int(np.searchsorted(self._offsets, flat, side="right") - 1)
        anchor = flat - int(self._offsets[scene_idx])
        header, arrays = self.headers[scene_idx], self._scene_arrays(scene_idx)
        order = np.asarray(self._pick_views(np.asarray(arrays.overlap), anchor, rng))
        images = (
            torch.from_numpy(arrays.images[order]).permute(0, 3, 1, 2).float().div_(255.0)
        )  # [S, 3, H, W]
        depth = torch.from_numpy(np.ascontiguousarray(arrays.depth[order]))  # [S, H, W]
        depth = torch.where(torch.isfinite(depth), depth, torch.zeros_like(depth))
        return Views(
            images=images,
            depth=depth,
            valid=depth > 0,
            K=torch.from_numpy(header.K[order].astype(np.float32)),
            cam_from_world=torch.from_numpy(header.cam_from_world[order].astype(np.float32)),
        )


@dataclass(frozen=True)
class BackboneBatch:
    """Model inputs and scene-normalised targets, first camera = world frame.

    Shapes:
        images B S 3 H W; depth, valid B S H W; points B S H W 3 (first-camera frame);
        pose_enc B S 9; cam_from_first B S 4 4; scale B (metres per normalised unit).
    """

    images: torch.Tensor
    depth: torch.Tensor
    valid: torch.Tensor
    points: torch.Tensor
    pose_enc: torch.Tensor
    cam_from_first: torch.Tensor
    scale: torch.Tensor
    positions: tuple[int, ...] = field(default_factory=tuple)


def normalize_to_first_view(views: Views, *, positions: tuple[int, ...] = ()) -> BackboneBatch:
    """Express a batch of views in the first camera's frame at unit mean point distance.

    ``cam_from_first[s] = cam_from_world[s] @ world_from_cam[0]``; GT points are each view's
    unprojected depth mapped into the first camera's frame; ``scale`` is the mean distance of the
    valid points to the first camera's centre, and depth, points and translations are divided
    by it. Computed in float64, returned in float32.

    Args:
        views: batched views (OpenCV ``cam_from_world``, z-depth, ``K`` in pixels).
        positions: stream positions carried along for seeding.

    Raises:
        ValueError: on malformed views or a sample without any valid pixel.

    Shapes:
        views [B, S, ...] -> BackboneBatch (see its docstring).
    """
    dims = views.validate(name="views")
    if "B" not in dims:
        raise ValueError("views: expected batched views [B, S, ...]")
    H, W = dims["H"], dims["W"]
    cam_from_world = views.cam_from_world.double()
    cam_from_first = cam_from_world @ invert_rigid(cam_from_world[:, :1])  # [B, S, 4, 4]
    depth = torch.where(views.valid, views.depth.double(), torch.zeros_like(views.depth, dtype=torch.float64))
    points = unproject_depth(
        depth, views.K.double(), world_from_cam=invert_rigid(cam_from_first)
    )  # [B, S, H, W, 3] in the first camera's frame
    num_valid = views.valid.flatten(1).sum(1)  # [B]
    if bool((num_valid == 0).any()):
        raise ValueError("views.valid: a sample has no valid pixel (cannot normalise its scale)")
    dist = torch.linalg.vector_norm(points, dim=-1) * views.valid  # [B, S, H, W]
    scale = dist.flatten(1).sum(1) / num_valid  # [B]
    inv = (1.0 / scale)[:, None, None, None]  # [B, 1, 1, 1]
    cam_from_first = cam_from_first.clone()
    cam_from_first[..., :3, 3] *= inv[..., 0]
    pose_enc = extri_intri_to_pose_encoding(cam_from_first[..., :3, :], views.K.double(), (H, W))  # [B, S, 9]
    return BackboneBatch(
        images=views.images.float(),
        depth=(depth * inv).float(),
        valid=views.valid,
        points=(points * inv[..., None]).float(),
        pose_enc=pose_enc.float(),
        cam_from_first=cam_from_first.float(),
        scale=scale.float(),
        positions=tuple(positions),
    )
