"""Torch datasets over scenes in the common format: S_src -> S_tgt samples and weighted mixtures.

:class:`SceneDataset` yields :class:`~z3d.data.sample.Z3DSample` items for any
``num_sources -> num_targets`` setting. It draws from the sequences mined into ``scene.json``
(keys ``"{k}to{m}"`` or ``"{k}to{m}:{bucket}"``) when the scenes have them, and otherwise
samples tuples on the fly from each scene's ``overlap.npy`` with the same rule as the miner.
Each item has its own generator, ``np.random.default_rng((seed, epoch, index))``: item
``index`` of epoch ``e`` is the same in every process and worker.

Scenes are opened lazily, memory-mapped, and kept in a small per-process cache (the cache is
not pickled, so a multi-worker ``DataLoader`` sends only paths and index arrays to workers).
Note that ``set_epoch`` on the main-process dataset reaches workers only when they are
re-created each epoch (the default ``persistent_workers=False``).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from z3d.data.mining import MiningConfig, sample_sequence, sequence_score
from z3d.data.sample import Views, Z3DSample
from z3d.data.scene import (
    SceneArrays,
    SceneHeader,
    list_scenes,
    open_scene_arrays,
    parse_sequence_key,
    read_scene_header,
)

_DEFAULT_OVERLAP_RANGE = (0.3, 0.95)
_MAX_TRIES = 64
_MAX_OPEN_SCENES = 16


def resize_views(
    images: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    size: tuple[int, int],
    *,
    ldi: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Centre-crop to the aspect ratio of ``size`` = (H', W'), then resize; update ``K``.

    Images are resampled bilinearly with antialiasing; depth and LDI by nearest neighbour so
    no depth is ever interpolated across an edge. With integer pixel centres a scale ``s``
    maps ``c -> (c + 0.5) * s - 0.5`` and ``f -> f * s``.

    Shapes:
        images [S, 3, H, W], depth [S, H, W], K [S, 3, 3], ldi [S, L, H, W]
        -> images [S, 3, H', W'], depth [S, H', W'], K [S, 3, 3], ldi [S, L, H', W'].
    """
    H, W = images.shape[-2:]
    Ht, Wt = size
    if (Ht, Wt) == (H, W):
        return images, depth, K, ldi
    if W * Ht > Wt * H:  # too wide: crop columns
        Hc, Wc = H, max(1, round(H * Wt / Ht))
    else:
        Hc, Wc = max(1, round(W * Ht / Wt)), W
    y0, x0 = (H - Hc) // 2, (W - Wc) // 2
    K = K.clone()
    K[:, 0, 2] -= x0
    K[:, 1, 2] -= y0
    sx, sy = Wt / Wc, Ht / Hc
    K[:, 0, :] *= sx  # fx, skew, cx
    K[:, 1, :] *= sy
    K[:, 0, 2] += 0.5 * sx - 0.5
    K[:, 1, 2] += 0.5 * sy - 0.5

    def crop(x: torch.Tensor) -> torch.Tensor:
        return x[..., y0 : y0 + Hc, x0 : x0 + Wc]

    images = F.interpolate(crop(images), size=(Ht, Wt), mode="bilinear", antialias=True, align_corners=False)
    depth = F.interpolate(crop(depth)[:, None], size=(Ht, Wt), mode="nearest-exact")[:, 0]  # [S, H', W']
    if ldi is not None:
        ldi = F.interpolate(crop(ldi), size=(Ht, Wt), mode="nearest-exact")  # [S, L, H', W']
    return images.clamp_(0.0, 1.0), depth, K, ldi


class SceneDataset(Dataset):
    """Samples of ``num_sources`` source and ``num_targets`` target views from scene directories.

    Args:
        root: dataset root holding ``<split>/<scene>/`` directories.
        split: ``"train"``, ``"test"`` or ``"ood"``.
        num_sources: source views per sample (the first is the reference camera).
        num_targets: target views per sample.
        sequence_key: mined sequences to draw from, e.g. ``"2to4"`` (every bucket) or
            ``"2to4:low"``; it must match the setting. None: ``"{k}to{m}"`` when mined, else
            sample from the overlap matrices.
        overlap_range: ``[lo, hi)`` for the weakest target's best co-visibility with a source;
            filters mined sequences, or drives on-the-fly sampling (default (0.3, 0.95)).
        resolution: output ``(H, W)``; None keeps the stored size.
        seed: base seed of the per-item generators.
        length: items per epoch; None = one per mined sequence (or per anchor view). With a
            length, each item draws its sequence / anchor at random.
        load_ldi: include the scenes' LDI when they have one.

    Shapes:
        each item: sources [num_sources, ...], targets [num_targets, ...] (see ``Views``).
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        *,
        num_sources: int,
        num_targets: int,
        sequence_key: str | None = None,
        overlap_range: tuple[float, float] | None = None,
        resolution: tuple[int, int] | None = None,
        seed: int = 0,
        length: int | None = None,
        load_ldi: bool = True,
    ) -> None:
        if num_sources < 1 or num_targets < 1:
            raise ValueError(f"num_sources, num_targets: must be >= 1, got {num_sources}, {num_targets}")
        if length is not None and length < 1:
            raise ValueError(f"length: must be positive, got {length}")
        if overlap_range is not None and not 0.0 <= overlap_range[0] < overlap_range[1] <= 1.0:
            raise ValueError(f"overlap_range: need 0 <= lo < hi <= 1, got {overlap_range}")
        if sequence_key is not None:
            k, m, _ = parse_sequence_key(sequence_key)
            if (k, m) != (num_sources, num_targets):
                raise ValueError(
                    f"sequence_key: {sequence_key!r} does not match {num_sources}to{num_targets}"
                )
        self.root, self.split = Path(root), split
        self.num_sources, self.num_targets = num_sources, num_targets
        self.sequence_key, self.overlap_range = sequence_key, overlap_range
        self.resolution = None if resolution is None else (int(resolution[0]), int(resolution[1]))
        self.seed, self.length, self.load_ldi = seed, length, load_ldi
        self.epoch = 0
        self.scene_dirs = list_scenes(self.root, split)
        if not self.scene_dirs:
            raise ValueError(f"{self.root / split}: no scenes found")
        self.headers = [read_scene_header(d) for d in self.scene_dirs]
        self._cache: OrderedDict[int, SceneArrays] = OrderedDict()
        self._build_index()

    # ------------------------------------------------------------------ index
    def _keys_for(self, sequences: dict[str, list[list[int]]] | None) -> list[str]:
        if not sequences:
            return []
        if self.sequence_key is not None and ":" in self.sequence_key:
            return [self.sequence_key] if self.sequence_key in sequences else []
        base = f"{self.num_sources}to{self.num_targets}"
        return sorted(key for key in sequences if key.split(":")[0] == base)

    def _build_index(self) -> None:
        """Flatten every usable sequence (or anchor view) of every scene into index arrays."""
        k = self.num_sources
        seq_scene, seq_rows, seq_keys = [], [], []
        anchor_scene, anchor_view = [], []
        key_names: list[str] = []
        for scene_idx, header in enumerate(self.headers):
            scene_dir = header.scene_dir
            keys = self._keys_for(header.sequences)
            overlap = None
            if "overlap" in header.arrays and (self.overlap_range is not None or not keys):
                overlap = np.load(scene_dir / "overlap.npy", mmap_mode="r")
            for key in keys:
                if key not in key_names:
                    key_names.append(key)
                for seq in header.sequences[key]:  # type: ignore[index]
                    if self.overlap_range is not None:
                        if overlap is None:
                            raise ValueError(
                                f"{scene_dir}: overlap_range needs overlap.npy (run `z3d data mine`)"
                            )
                        lo, hi = self.overlap_range
                        if not lo <= sequence_score(overlap, seq, k) < hi:
                            continue
                    seq_scene.append(scene_idx)
                    seq_rows.append(seq)
                    seq_keys.append(key_names.index(key))
            if overlap is not None and not keys:
                views = np.arange(header.num_views)
                off_diag = np.asarray(overlap) - np.eye(header.num_views, dtype=np.float32)
                lo = (self.overlap_range or _DEFAULT_OVERLAP_RANGE)[0]
                for view in views[off_diag.max(axis=1) >= lo]:
                    anchor_scene.append(scene_idx)
                    anchor_view.append(int(view))
        self.key_names = tuple(key_names)
        if seq_rows:
            self.mode = "sequences"
            self.pool_scene = np.asarray(seq_scene, dtype=np.int64)
            self.pool_rows = np.asarray(seq_rows, dtype=np.int64)  # [M, k+m]
            self.pool_keys = np.asarray(seq_keys, dtype=np.int64)
        elif self.sequence_key is not None:
            raise ValueError(f"{self.root / self.split}: no scene has sequences {self.sequence_key!r}")
        elif anchor_view:
            self.mode = "overlap"
            self.pool_scene = np.asarray(anchor_scene, dtype=np.int64)
            self.pool_rows = np.asarray(anchor_view, dtype=np.int64)[:, None]  # [M, 1]
            self.pool_keys = np.full(len(anchor_view), -1, dtype=np.int64)
        else:
            raise ValueError(
                f"{self.root / self.split}: no {self.num_sources}to{self.num_targets} sequences and no usable "
                f"overlap.npy; run `z3d data mine --root {self.root}` first"
            )

    # ------------------------------------------------------------------ dataset protocol
    def __len__(self) -> int:
        return int(self.length if self.length is not None else len(self.pool_rows))

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch that seeds every item's generator."""
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()  # memory maps are reopened per process, never pickled
        return state

    def __repr__(self) -> str:
        return (
            f"SceneDataset(root={str(self.root)!r}, split={self.split!r}, num_sources={self.num_sources!r}, "
            f"num_targets={self.num_targets!r}, sequence_key={self.sequence_key!r}, "
            f"overlap_range={self.overlap_range!r}, resolution={self.resolution!r}, seed={self.seed!r}, "
            f"length={self.length!r}, load_ldi={self.load_ldi!r})"
        )

    def _arrays(self, scene_idx: int) -> SceneArrays:
        """The memory-mapped arrays of a scene, opened once per process (a small LRU cache)."""
        arrays = self._cache.get(scene_idx)
        if arrays is None:
            arrays = open_scene_arrays(self.headers[scene_idx], mmap=True, load_ldi=self.load_ldi)
            self._cache[scene_idx] = arrays
            while len(self._cache) > _MAX_OPEN_SCENES:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(scene_idx)
        return arrays

    def _draw(self, index: int, rng: np.random.Generator) -> tuple[int, list[int], str | None]:
        """The scene, the view tuple and the sequence key of item ``index``."""
        pick = index if self.length is None else int(rng.integers(len(self.pool_rows)))
        if self.mode == "sequences":
            key = self.key_names[int(self.pool_keys[pick])]
            return int(self.pool_scene[pick]), self.pool_rows[pick].tolist(), key
        target_range = self.overlap_range or _DEFAULT_OVERLAP_RANGE
        for _ in range(_MAX_TRIES):
            scene_idx = int(self.pool_scene[pick])
            overlap = np.asarray(self._arrays(scene_idx).overlap)
            seq = sample_sequence(
                overlap, int(self.pool_rows[pick, 0]), self.num_sources, self.num_targets,
                target_range=target_range, source_range=MiningConfig().source_range, rng=rng,
            )  # fmt: skip
            if seq is not None:
                return scene_idx, seq, None
            pick = int(rng.integers(len(self.pool_rows)))
        raise RuntimeError(
            f"{self.root / self.split}: found no {self.num_sources}to{self.num_targets} tuple with target "
            f"overlap in {target_range} after {_MAX_TRIES} anchors; relax overlap_range or mine sequences"
        )

    def _views(self, header: SceneHeader, arrays: SceneArrays, idx: list[int]) -> Views:
        order = np.asarray(idx)
        # Fancy indexing copies just these views out of the memory maps.
        images = (
            torch.from_numpy(arrays.images[order]).permute(0, 3, 1, 2).float().div_(255.0)
        )  # [S, 3, H, W]
        depth = torch.from_numpy(arrays.depth[order])  # [S, H, W]
        K = torch.from_numpy(header.K[order].astype(np.float32))  # [S, 3, 3]
        cam_from_world = torch.from_numpy(header.cam_from_world[order].astype(np.float32))  # [S, 4, 4]
        ldi = None
        if arrays.ldi is not None:
            ldi = torch.from_numpy(arrays.ldi[order])  # [S, L, H, W]
        if self.resolution is not None:
            images, depth, K, ldi = resize_views(images, depth, K, self.resolution, ldi=ldi)
        return Views(images=images, depth=depth, valid=depth > 0, K=K, cam_from_world=cam_from_world, ldi=ldi)

    def __getitem__(self, index: int) -> Z3DSample:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        rng = np.random.default_rng((self.seed, self.epoch, index))
        scene_idx, seq, key = self._draw(index, rng)
        header, arrays = self.headers[scene_idx], self._arrays(scene_idx)
        sources, targets = seq[: self.num_sources], seq[self.num_sources :]
        meta = {
            "dataset": header.meta.get("dataset", self.root.name),
            "scene": header.name,
            "split": header.split,
            "units": header.units,
            "is_metric": header.is_metric,
            "source_idx": sources,
            "target_idx": targets,
            "sequence_key": key,
            "bucket": None if key is None else parse_sequence_key(key)[2],
            "index": index,
            "epoch": self.epoch,
        }
        sample = Z3DSample(
            sources=self._views(header, arrays, sources),
            targets=self._views(header, arrays, targets),
            meta=meta,
        )
        return sample.validate()


class Mixture(Dataset):
    """A weighted mixture of datasets; ``repr`` round-trips through ``eval``.

    Item ``i`` draws a component with probability proportional to its weight and an index
    into it uniformly, from ``np.random.default_rng((seed, epoch, i))``; the sample's meta gains
    ``"component"`` (the component's position).

    Args:
        components: ``[(dataset, weight), ...]`` with positive weights (normalised here).
        length: items per epoch (default: the sum of the component lengths).
        seed: base seed of the per-item generators.
    """

    def __init__(
        self, components: Sequence[tuple[Dataset, float]], *, length: int | None = None, seed: int = 0
    ):
        if not components:
            raise ValueError("components: a mixture needs at least one dataset")
        weights = np.asarray([float(w) for _, w in components])
        if not np.isfinite(weights).all() or (weights <= 0).any():
            raise ValueError(f"components: weights must be positive and finite, got {weights.tolist()}")
        if length is not None and length < 1:
            raise ValueError(f"length: must be positive, got {length}")
        self.components = [(dataset, float(w)) for dataset, w in components]
        self.probs = weights / weights.sum()
        self.length, self.seed, self.epoch = length, seed, 0

    def __len__(self) -> int:
        return int(self.length if self.length is not None else sum(len(d) for d, _ in self.components))

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch here and in every component that has ``set_epoch``."""
        self.epoch = int(epoch)
        for dataset, _ in self.components:
            if hasattr(dataset, "set_epoch"):
                dataset.set_epoch(epoch)

    def __repr__(self) -> str:
        parts = ", ".join(f"({dataset!r}, {weight!r})" for dataset, weight in self.components)
        return f"Mixture([{parts}], length={self.length!r}, seed={self.seed!r})"

    def __getitem__(self, index: int) -> Z3DSample:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        rng = np.random.default_rng((self.seed, self.epoch, index))
        component = int(rng.choice(len(self.components), p=self.probs))
        dataset = self.components[component][0]
        sample = dataset[int(rng.integers(len(dataset)))]
        return replace(sample, meta={**sample.meta, "component": component})
