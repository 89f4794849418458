"""The Z3D feature cache: frozen-backbone tokens of a fixed sample set, written once, read many times.

Training Z3D only ever needs, per sample, (1) the source views' patch tokens at every DPT
tap, the sources encoded alone, (2) the target views' patch tokens at ``target_tap``,
encoded jointly after the sources (DECISIONS §1), (3) the cameras and (4) the median valid
depth of source 0 (the pose scale, DECISIONS §5). With a frozen backbone these never
change, so ``z3d features`` computes them once and training reads them instead of running
the backbone every step.

Layout of a cache directory::

    cache.json                  the plan: backbone, dataset, setting, dtype, shard size
    shards/shard_00000.safetensors  samples [0, shard_size), each shard written atomically
    ...
    index.json                  written last: the cache is complete only when it exists

A shard holds, for sample ``i``: ``{i}.source_tap{l}`` ``[S_src, P, C]`` per tap ``l``,
``{i}.target_tokens`` ``[S_tgt, P, C]``, ``{i}.cam_from_world_src`` ``[S_src, 4, 4]``,
``{i}.cam_from_world_tgt`` ``[S_tgt, 4, 4]``, ``{i}.depth_scale`` ``[]``, and (format 2) the
intrinsics ``{i}.K_src`` ``[S_src, 3, 3]`` / ``{i}.K_tgt`` ``[S_tgt, 3, 3]`` and the 3DFM's own
depth of the sources ``{i}.source_depth`` ``[S_src, H, W]`` (decoded from the cached source
taps, in the 3DFM's units), which the ray and reprojection-prior camera conditionings read.
A cache written with ``render_tokens=True`` (``z3d features --render-tokens``; its plan and
index say ``"render_tokens": true``) also holds ``{i}.render_tokens`` ``[S_tgt, P, C]``: the
``target_tap`` tokens of the target views rendered from the sources
(:func:`z3d.model.render_target_tokens`, the ``"rays_render"`` conditioning's input).
An interrupted write is resumed: shards already on disk under the same plan are kept.
Format-1 caches still load; their samples carry no intrinsics or source depth.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch.utils.data import ConcatDataset, Dataset

from z3d.data.sample import collate
from z3d.utils.io import atomic_path, write_json_atomic
from z3d.utils.shapes import check_shapes

CacheDType = Literal["float32", "bfloat16", "float16"]
_DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32,
    "bfloat16": torch.bfloat16,
    "float16": torch.float16,
}
PLAN_NAME = "cache.json"
INDEX_NAME = "index.json"
FORMAT = "z3d-feature-cache"
FORMAT_VERSION = 2


@dataclass(frozen=True, kw_only=True)
class CachedFeatures:
    """Everything the Z3D loss needs from one sample, without images.

    Shapes:
        source_taps L x [S_src, P, C]; target_tokens [S_tgt, P, C];
        cam_from_world_src [S_src, 4, 4]; cam_from_world_tgt [S_tgt, 4, 4]; depth_scale [];
        K_src [S_src, 3, 3]; K_tgt [S_tgt, 3, 3]; source_depth [S_src, H, W] (3DFM units);
        render_tokens [S_tgt, P, C] (the rendered target views' tokens, when cached);
        grid: the patch grid ``(h, w)`` with ``P = h·w``.
    """

    source_taps: tuple[torch.Tensor, ...]
    target_tokens: torch.Tensor
    cam_from_world_src: torch.Tensor
    cam_from_world_tgt: torch.Tensor
    depth_scale: torch.Tensor
    grid: tuple[int, int]
    K_src: torch.Tensor | None = None
    K_tgt: torch.Tensor | None = None
    source_depth: torch.Tensor | None = None
    render_tokens: torch.Tensor | None = None


@torch.no_grad()
def encode_features(
    backbone, src_images: torch.Tensor, tgt_images: torch.Tensor
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, tuple[int, int]]:
    """Source taps (sources encoded alone) and target tokens (encoded jointly after the sources).

    :func:`z3d.model.encode_source_tokens` and :func:`z3d.model.encode_target_tokens` together.

    Args:
        backbone: a frozen :class:`~z3d.backbones.base.TokenBackbone`.
        src_images: source RGB in [0, 1].
        tgt_images: target RGB in [0, 1].

    Returns:
        ``(source_taps, target_tokens, grid)`` in float32.

    Shapes:
        src_images [B, S_src, 3, H, W], tgt_images [B, S_tgt, 3, H, W]
        -> L x [B, S_src, P, C], [B, S_tgt, P, C], (h, w).
    """
    check_shapes(src_images=(src_images, "B S_src 3 H W"), tgt_images=(tgt_images, "B S_tgt 3 H W"))
    from z3d.model import encode_source_tokens, encode_target_tokens

    source_taps, grid = encode_source_tokens(backbone, src_images)
    target_tokens = encode_target_tokens(backbone, src_images, tgt_images)  # [B, S_tgt, P, C]
    return tuple(source_taps), target_tokens, grid


def source0_depth_scale(depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Median valid depth of source 0 of each sample (DECISIONS §5); see ``z3d.model``."""
    from z3d.model import source_depth_scale

    return source_depth_scale(depth, valid)


# -- writing ----------------------------------------------------------------------------------
def _shard_path(directory: Path, shard_idx: int) -> Path:
    return directory / "shards" / f"shard_{shard_idx:05d}.safetensors"


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read ({type(err).__name__}: {err})") from err


def _add_batch(
    tensors: dict[str, torch.Tensor],
    backbone,
    batch,
    *,
    first_index: int,
    store: torch.dtype,
    device: torch.device | str,
    autocast,
    render: bool = False,
) -> None:
    """Encode one collated batch and add its per-sample tensors to a shard's dict."""
    src, tgt = batch.sources, batch.targets
    with autocast:
        taps, tokens, grid = encode_features(backbone, src.images.to(device), tgt.images.to(device))
    with torch.no_grad():
        src_depth = backbone.decode_depth(list(taps), grid=grid).depth.float()  # [B, S_src, H, W]
    scale = source0_depth_scale(src.depth, src.valid)  # [B]
    rendered = None
    if render:
        from z3d.model import render_target_tokens

        with autocast:
            rendered = render_target_tokens(
                backbone, src.images.to(device), src_depth, K_src=src.K, cam_from_world_src=src.cam_from_world,
                K_tgt=tgt.K, cam_from_world_tgt=tgt.cam_from_world, pose_scale=scale,
            )  # fmt: skip  # [B, S_tgt, P, C]
    for j in range(tokens.shape[0]):
        i = first_index + j
        for tap_idx, tap in enumerate(taps):
            tensors[f"{i}.source_tap{tap_idx}"] = tap[j].to(store).cpu().contiguous()
        tensors[f"{i}.target_tokens"] = tokens[j].to(store).cpu().contiguous()
        tensors[f"{i}.cam_from_world_src"] = src.cam_from_world[j].float().contiguous()
        tensors[f"{i}.cam_from_world_tgt"] = tgt.cam_from_world[j].float().contiguous()
        tensors[f"{i}.depth_scale"] = scale[j].float().reshape(()).clone()
        tensors[f"{i}.K_src"] = src.K[j].float().contiguous()
        tensors[f"{i}.K_tgt"] = tgt.K[j].float().contiguous()
        tensors[f"{i}.source_depth"] = src_depth[j].to(torch.float16).cpu().contiguous()
        if rendered is not None:
            tensors[f"{i}.render_tokens"] = rendered[j].to(store).cpu().contiguous()


def write_feature_cache(
    backbone,
    dataset: Dataset,
    out: str | Path,
    *,
    backbone_info: dict[str, Any],
    shard_size: int = 256,
    batch_size: int = 8,
    dtype: CacheDType = "float32",
    device: torch.device | str = "cpu",
    autocast_dtype: torch.dtype | None = None,
    overwrite: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
    render_tokens: bool = False,
) -> Path:
    """Encode every sample of ``dataset`` with the frozen ``backbone`` into a cache at ``out``.

    Args:
        backbone: the frozen 3DFM (a ``TokenBackbone``), already on ``device``.
        dataset: yields :class:`~z3d.data.sample.Z3DSample` items (e.g. ``SceneDataset``).
        out: the cache directory.
        backbone_info: identifies the backbone (``{"arch", "config", "path"}``); recorded in
            the plan and checked by the trainer.
        shard_size: samples per shard file.
        batch_size: samples encoded together.
        dtype: storage dtype of the tokens (cameras and scales stay float32).
        device: where the backbone runs.
        autocast_dtype: run the backbone under autocast in this dtype (``None``: full precision).
        overwrite: replace a cache written under a different plan (default: refuse).
        on_progress: called with ``(samples_done, total)`` after every shard.
        render_tokens: also store the rendered target views' tokens (``"rays_render"``; one
            more backbone pass of every sample's sources and targets).

    Returns:
        ``out``.

    Raises:
        ValueError: ``out`` holds a cache of a different plan and ``overwrite`` is false.
    """
    from safetensors.torch import save_file

    if shard_size < 1 or batch_size < 1:
        raise ValueError(f"shard_size, batch_size: must be >= 1, got {shard_size}, {batch_size}")
    if dtype not in _DTYPES:
        raise ValueError(f"dtype: {dtype!r} is not one of {tuple(_DTYPES)}")
    out = Path(out)
    total = len(dataset)  # type: ignore[arg-type]
    plan = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "backbone": backbone_info,
        "dataset": repr(dataset),
        "num_samples": total,
        "shard_size": shard_size,
        "dtype": dtype,
        "tap_layers": list(backbone.tap_layers),
        "target_tap": backbone.target_tap,
        "token_dim": backbone.token_dim,
    }
    if render_tokens:  # absent otherwise, so the plans of caches without them are unchanged
        plan["render_tokens"] = True
    plan_path = out / PLAN_NAME
    if plan_path.is_file():
        old = _read_json(plan_path)
        if old != plan:
            if not overwrite:
                raise ValueError(
                    f"{plan_path}: {out} holds a feature cache of a different plan; "
                    "pass --overwrite (or choose another --out)"
                )
            for stale in (out / "shards").glob("shard_*.safetensors"):
                stale.unlink()
            (out / INDEX_NAME).unlink(missing_ok=True)
    write_json_atomic(plan_path, plan)
    if total == 0:
        raise ValueError(f"{out}: the dataset is empty; nothing to cache")
    first = dataset[0]
    H, W = first.sources.images.shape[-2:]
    index = {
        **plan,
        "num_sources": int(first.sources.images.shape[0]),
        "num_targets": int(first.targets.images.shape[0]),
        "image_size": [int(H), int(W)],
        "grid": [int(H) // backbone.patch_size, int(W) // backbone.patch_size],
        "num_shards": (total + shard_size - 1) // shard_size,
    }
    store = _DTYPES[dtype]
    autocast = (
        torch.autocast(torch.device(device).type, dtype=autocast_dtype)
        if autocast_dtype is not None
        else contextlib.nullcontext()
    )
    for shard_idx in range(index["num_shards"]):
        start, stop = shard_idx * shard_size, min(total, (shard_idx + 1) * shard_size)
        path = _shard_path(out, shard_idx)
        if not path.is_file():  # else: completed under the same plan before an interruption
            tensors: dict[str, torch.Tensor] = {}
            for b0 in range(start, stop, batch_size):
                batch = collate([dataset[i] for i in range(b0, min(stop, b0 + batch_size))])
                _add_batch(
                    tensors, backbone, batch, first_index=b0, store=store, device=device, autocast=autocast,
                    render=render_tokens,
                )  # fmt: skip
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:
                save_file(
                    tensors, str(tmp), metadata={"format": FORMAT, "start": str(start), "stop": str(stop)}
                )
        if on_progress is not None:
            on_progress(stop, total)
    write_json_atomic(out / INDEX_NAME, index)  # last: marks the cache complete
    return out


# -- reading ----------------------------------------------------------------------------------
class _CachedSamples:
    """What a feature cache (or a union of like ones) says of its samples, read from ``index``."""

    index: dict[str, Any]

    @property
    def grid(self) -> tuple[int, int]:
        return (int(self.index["grid"][0]), int(self.index["grid"][1]))

    @property
    def num_sources(self) -> int:
        return int(self.index["num_sources"])

    @property
    def num_targets(self) -> int:
        return int(self.index["num_targets"])

    @property
    def token_dim(self) -> int:
        return int(self.index["token_dim"])

    @property
    def backbone_info(self) -> dict[str, Any]:
        return dict(self.index.get("backbone", {}))

    def target_tokens(self, indices: Sequence[int]) -> list[torch.Tensor]:
        """Target tokens of ``indices`` (the standardiser's calibration set)."""
        return [self[i].target_tokens for i in indices]  # type: ignore[index]


class FeatureCache(_CachedSamples, Dataset):
    """A complete feature cache as a dataset of :class:`CachedFeatures`.

    Args:
        directory: a directory written by :func:`write_feature_cache`.

    Raises:
        FileNotFoundError: ``index.json`` is missing (an unfinished or absent cache).
        ValueError: the index is malformed or of another format.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        index_path = self.directory / INDEX_NAME
        if not index_path.is_file():
            raise FileNotFoundError(
                f"{index_path}: not a complete feature cache (index.json missing; run `z3d features`)"
            )
        index = _read_json(index_path)
        if index.get("format") != FORMAT:
            raise ValueError(f"{index_path}: field 'format' is {index.get('format')!r}, expected {FORMAT!r}")
        for key in (
            "num_samples",
            "shard_size",
            "grid",
            "tap_layers",
            "token_dim",
            "num_sources",
            "num_targets",
        ):
            if key not in index:
                raise ValueError(f"{index_path}: missing field {key!r}")
        self.index = index
        self.num_taps = len(index["tap_layers"])
        self._handles: dict[int, Any] = {}  # open shards (memory-mapped), per process

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_handles"] = {}  # file handles are reopened per worker, never pickled
        return state

    def _shard(self, shard_idx: int):
        from safetensors import safe_open

        handle = self._handles.get(shard_idx)
        if handle is None:
            path = _shard_path(self.directory, shard_idx)
            if not path.is_file():
                raise FileNotFoundError(f"{path}: shard missing from the feature cache")
            if len(self._handles) >= 4:
                self._handles.pop(next(iter(self._handles)))
            handle = self._handles[shard_idx] = safe_open(str(path), framework="pt")
        return handle

    def __len__(self) -> int:
        return int(self.index["num_samples"])

    def __repr__(self) -> str:
        return f"FeatureCache({str(self.directory)!r})"

    def __getitem__(self, i: int) -> CachedFeatures:
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} cached samples")
        f = self._shard(i // int(self.index["shard_size"]))

        def get(name: str) -> torch.Tensor:
            return f.get_tensor(f"{i}.{name}")

        has_geometry = int(self.index.get("format_version", 1)) >= 2
        return CachedFeatures(
            source_taps=tuple(get(f"source_tap{k}").float() for k in range(self.num_taps)),
            target_tokens=get("target_tokens").float(),
            cam_from_world_src=get("cam_from_world_src"),
            cam_from_world_tgt=get("cam_from_world_tgt"),
            depth_scale=get("depth_scale"),
            grid=self.grid,
            K_src=get("K_src") if has_geometry else None,
            K_tgt=get("K_tgt") if has_geometry else None,
            source_depth=get("source_depth").float() if has_geometry else None,
            render_tokens=get("render_tokens").float() if self.index.get("render_tokens") else None,
        )


class FeatureCaches(_CachedSamples, ConcatDataset):
    """Several feature caches of the same kind as one dataset, in the order given.

    Every cache must hold the same sample shape (grid, taps, sources and targets, token
    width) from the same backbone; item ``i`` of the union is item ``i - offset`` of the
    cache it falls in (``torch.utils.data.ConcatDataset``), so positions (and the per-item
    generators) stay deterministic.

    Args:
        caches: the member caches (at least one).

    Raises:
        ValueError: no cache, or caches that differ in any of the fields above (naming both).
    """

    def __init__(self, caches: Sequence[FeatureCache]) -> None:
        if not caches:
            raise ValueError("FeatureCaches: need at least one feature cache")
        first = caches[0]
        for other in caches[1:]:
            for key in (
                "grid",
                "tap_layers",
                "token_dim",
                "num_sources",
                "num_targets",
                "image_size",
                "render_tokens",
            ):
                if first.index.get(key) != other.index.get(key):
                    raise ValueError(
                        f"{other.directory}: field {key!r} is {other.index.get(key)!r}, "
                        f"{first.directory} has {first.index.get(key)!r}"
                    )
            if first.backbone_info.get("config") != other.backbone_info.get("config"):
                raise ValueError(f"{other.directory}: written with another backbone than {first.directory}")
        super().__init__(caches)
        self.index = first.index

    def __repr__(self) -> str:
        return f"FeatureCaches({[str(c.directory) for c in self.datasets]!r})"
