"""Scene assembly and parallel generation of the toy world.

One scene = one furnished room (or, in the ``ood`` split, sometimes the samurai monastery)
rendered from ``num_views`` cameras: RGB, z-depth, a ``ldi_layers``-layer LDI and instance ids,
written with :func:`z3d.data.scene.write_scene`. Everything is a pure function of
``(seed, split, index)``, so scenes are reproducible and workers need no shared state.

Splits: ``train`` and ``test`` draw furniture from the same collections (with seeds that never
coincide, because the split is part of the seed); ``ood`` uses a collection never seen in
training (``KatorLegaz``) and, when ``pybullet_data`` is installed, the samurai monastery.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Literal

import numpy as np

from z3d.data.scene import Scene, write_scene
from z3d.world.attribution import AttributionRecord, record_for, unique_records, write_attribution_file
from z3d.world.furniture import FURNITURE_ENV, FurnitureLibrary, resolve_furniture_root
from z3d.world.layout import LayoutConfig, Placement, furnish
from z3d.world.monastery import MONASTERY_RECORD, load_monastery, monastery_path, monastery_trajectory
from z3d.world.primitives import ProceduralLibrary
from z3d.world.renderer import RenderConfig, RenderScene, invert_pose, pixel_rays, render_view
from z3d.world.rooms import RoomConfig, build_room_shell, sample_room_shape
from z3d.world.trajectories import TrajectoryConfig, intrinsics, room_trajectory

logger = logging.getLogger(__name__)

Split = Literal["train", "test", "ood"]
SPLIT_CODES: dict[str, int] = {"train": 0, "test": 1, "ood": 2}
# Furniture collections per split: the ood split holds out a whole collection.
SPLIT_COLLECTIONS: dict[str, tuple[str, ...]] = {
    "train": ("Scopia", "BlendSwap-CC-0", "BlendSwap-CC-BY"),
    "test": ("Scopia", "BlendSwap-CC-0", "BlendSwap-CC-BY"),
    "ood": ("KatorLegaz",),
}
GENERATOR_VERSION = 1


@dataclass(frozen=True, kw_only=True)
class WorldConfig:
    """Everything that determines a generated toy-world scene.

    Attributes:
        split: which split the scenes belong to (selects furniture collections).
        seed: base seed; scene ``i`` of a split is a pure function of ``(seed, split, i)``.
        num_views: cameras per scene.
        width: image width in pixels.
        height: image height in pixels.
        furniture_root: folder of ``.sh3f`` files, ``"auto"`` (``$Z3D_FURNITURE_DIR`` or the
            Debian location) or ``None`` to force procedural furniture.
        cache_dir: furniture mesh cache (``None``: ``$Z3D_CACHE/furniture`` or ``~/.cache``).
        collections: furniture collections to draw from (``None``: the split's, see
            ``SPLIT_COLLECTIONS``); e.g. ``("BlendSwap-CC-0",)`` for public-domain models only.
        monastery_every: in the ood split, every k-th scene is the monastery when available (0: never).
        room: room-shell sampling.
        layout: furniture placement.
        trajectory: camera sampling (including the field of view).
        render: shading and LDI depth.
    """

    split: Split = "train"
    seed: int = 0
    num_views: int = 24
    width: int = 112
    height: int = 112
    furniture_root: str | None = "auto"
    cache_dir: str | None = None
    collections: tuple[str, ...] | None = None
    monastery_every: int = 4
    room: RoomConfig = field(default_factory=RoomConfig)
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        if self.split not in SPLIT_CODES:
            raise ValueError(f"WorldConfig.split: {self.split!r} is not one of {tuple(SPLIT_CODES)}")
        if self.seed < 0:
            raise ValueError(f"WorldConfig.seed: expected >= 0, got {self.seed}")
        if self.num_views < 1:
            raise ValueError(f"WorldConfig.num_views: expected >= 1, got {self.num_views}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"WorldConfig.width/height: expected >= 8, got {self.width}x{self.height}")


@dataclass(frozen=True, kw_only=True)
class SceneSummary:
    """What one worker reports back about the scene it wrote."""

    name: str
    path: str
    kind: Literal["room", "monastery"]
    furniture_source: Literal["sweethome3d", "procedural", "none"]
    num_faces: int
    seconds: float
    cpu_seconds: float


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The random generator of scene ``index`` of ``split`` (independent across all three)."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(SPLIT_CODES[split], index)))


def scene_name(config: WorldConfig, index: int) -> str:
    """Directory name of scene ``index``."""
    return f"{config.split}_s{config.seed}_{index:05d}"


@functools.lru_cache(maxsize=8)
def _sweethome_library(root: str, collections: tuple[str, ...], cache_dir: str | None) -> FurnitureLibrary:
    # One library per process: the catalogue and the in-memory mesh cache are reused across scenes.
    return FurnitureLibrary(
        Path(root), collections=collections, cache_dir=None if cache_dir is None else Path(cache_dir)
    )


def furniture_library(config: WorldConfig) -> FurnitureLibrary | ProceduralLibrary:
    """The furniture source for ``config``: Sweet Home 3D collections, or procedural primitives."""
    root = resolve_furniture_root(config.furniture_root)
    if root is None:
        return ProceduralLibrary(seed=SPLIT_CODES[config.split])
    collections = config.collections if config.collections is not None else SPLIT_COLLECTIONS[config.split]
    return _sweethome_library(str(root), tuple(collections), config.cache_dir)


def uses_fallback(config: WorldConfig) -> bool:
    """Whether scenes of ``config`` will be furnished with procedural primitives."""
    return resolve_furniture_root(config.furniture_root) is None


def is_monastery_scene(config: WorldConfig, index: int) -> bool:
    """Whether scene ``index`` is the samurai monastery (ood split, every k-th, when installed)."""
    return (
        config.split == "ood"
        and config.monastery_every > 0
        and index % config.monastery_every == config.monastery_every - 1
        and monastery_path() is not None
    )


def _instance_table(shell_names: list[str], placements: list[Placement]) -> list[dict]:
    table = [{"id": k, "name": name, "kind": name.split("_")[0]} for k, name in enumerate(shell_names)]
    for k, p in enumerate(placements):
        table.append(
            {
                "id": len(shell_names) + k,
                "name": p.item.name,
                "kind": p.role,
                "category": p.item.category,
                "collection": p.item.collection,
                "item_id": p.item.item_id,
            }
        )
    return table


def content_scorer(
    scene: RenderScene, *, first_object_id: int, config: WorldConfig, probe_width: int = 16
) -> Callable[[np.ndarray], float]:
    """``cam_from_world -> fraction`` of a tiny probe render whose first hit is an object.

    Instance ids below ``first_object_id`` (the room shell) do not count.
    """
    probe_height = max(4, round(probe_width * config.height / config.width))
    # Same field of view as the real images, at probe resolution.
    K = intrinsics(probe_width, probe_height, config.trajectory.fov_deg)

    def score(cam_from_world: np.ndarray) -> float:
        origins, directions = pixel_rays(K, invert_pose(cam_from_world), probe_height, probe_width)
        hit = scene.intersect(origins, directions)
        instance = np.where(hit["face"] >= 0, scene.face_instance[np.maximum(hit["face"], 0)], -1)
        return float(np.mean(instance >= first_object_id))

    return score


def build_room(config: WorldConfig, index: int) -> tuple[RenderScene, np.ndarray, list[str], dict]:
    """Assemble furnished room ``index``: the render scene, cameras, view labels and metadata.

    Returns:
        ``(scene, cam_from_world [N, 4, 4], labels, meta)``.
    """
    rng = scene_rng(config.seed, config.split, index)
    library = furniture_library(config)
    shape = sample_room_shape(rng, config.room)
    shell = build_room_shell(shape, rng, config.room)
    theme, placements = furnish(shape, library.items, rng, config.layout)
    parts = [(mesh, k) for k, (_, mesh) in enumerate(shell.parts)]
    for k, p in enumerate(placements):
        parts.append((library.mesh(p.item).transformed(p.world_from_asset), len(shell.parts) + k))
    scene = RenderScene(parts, point_lights=shell.point_lights)
    score = content_scorer(scene, first_object_id=len(shell.parts), config=config)
    cam_from_world, labels = room_trajectory(
        shape, placements, rng, config.num_views, config.trajectory, content_score=score
    )
    records = unique_records(record_for(p.item) for p in placements)
    meta = {
        "kind": "room",
        "room": {
            "shape": shape.kind,
            "width_m": shape.width,
            "depth_m": shape.depth,
            "height_m": shape.height,
            "notch": None if shape.notch is None else list(shape.notch),
            "theme": theme,
            "textures": shell.textures,
        },
        "furniture_source": "procedural" if isinstance(library, ProceduralLibrary) else "sweethome3d",
        "collections": list(library.collections),
        "instances": _instance_table([name for name, _ in shell.parts], placements),
        "attribution": [r.to_json() for r in records],
    }
    return scene, cam_from_world, labels, meta


@functools.lru_cache(maxsize=1)
def _monastery_parts(path: str) -> tuple:
    return tuple(load_monastery(Path(path)))


def build_monastery(config: WorldConfig, index: int) -> tuple[RenderScene, np.ndarray, list[str], dict]:
    """Assemble the monastery scene ``index`` (same return values as :func:`build_room`)."""
    path = monastery_path()
    if path is None:
        raise FileNotFoundError("pybullet_data/samurai_monastry.obj: not installed (pip install pybullet)")
    rng = scene_rng(config.seed, config.split, index)
    named = _monastery_parts(str(path))
    scene = RenderScene([(mesh, k) for k, (_, mesh) in enumerate(named)])
    cam_from_world, labels = monastery_trajectory(scene, rng, config.num_views, config.trajectory)
    record: AttributionRecord = MONASTERY_RECORD
    meta = {
        "kind": "monastery",
        "furniture_source": "none",
        "collections": [record.collection],
        "instances": [{"id": k, "name": name, "kind": "structure"} for k, (name, _) in enumerate(named)],
        "attribution": [record.to_json()],
    }
    return scene, cam_from_world, labels, meta


def generate_scene(config: WorldConfig, index: int) -> Scene:
    """Build and render scene ``index`` of ``config`` (in memory; see :func:`write_generated_scene`).

    Returns:
        A :class:`z3d.data.scene.Scene` in metres with LDI and instance ids.

    Shapes:
        images [N, H, W, 3], depth [N, H, W], ldi [N, L, H, W], instance [N, H, W], K [N, 3, 3],
        cam_from_world [N, 4, 4].
    """
    build = build_monastery if is_monastery_scene(config, index) else build_room
    scene, cam_from_world, labels, meta = build(config, index)
    K = intrinsics(config.width, config.height, config.trajectory.fov_deg)
    views = [
        render_view(scene, K, T, height=config.height, width=config.width, config=config.render)
        for T in cam_from_world
    ]
    meta = {
        "generator": "z3d.world",
        "generator_version": GENERATOR_VERSION,
        "seed": config.seed,
        "index": index,
        "fov_deg": config.trajectory.fov_deg,
        "num_faces": scene.num_faces,
        "trajectory": labels,
        **meta,
    }
    return Scene(
        name=scene_name(config, index),
        split=config.split,
        images=np.stack([v.rgb for v in views]),  # (N, H, W, 3)
        depth=np.stack([v.depth for v in views]),  # (N, H, W)
        K=np.repeat(K[None], len(views), axis=0),  # (N, 3, 3)
        cam_from_world=np.asarray(cam_from_world, dtype=np.float64),
        units="m",
        is_metric=True,
        ldi=np.stack([v.ldi for v in views]),  # (N, L, H, W)
        instance=np.stack([v.instance for v in views]),  # (N, H, W)
        meta=meta,
    )


def write_generated_scene(config: WorldConfig, index: int, out: str) -> SceneSummary:
    """Generate scene ``index`` and write it atomically under ``out`` (the worker entry point)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    scene = generate_scene(config, index)
    path = write_scene(scene, Path(out))
    return SceneSummary(
        name=scene.name,
        path=str(path),
        kind=scene.meta["kind"],
        furniture_source=scene.meta["furniture_source"],
        num_faces=int(scene.meta["num_faces"]),
        seconds=time.perf_counter() - start,
        cpu_seconds=time.process_time() - cpu_start,
    )


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core: no thread oversubscription


def generate_dataset(
    config: WorldConfig,
    out: Path,
    *,
    num_scenes: int,
    workers: int = 1,
    start_index: int = 0,
    on_done: Callable[[SceneSummary], None] | None = None,
) -> list[SceneSummary]:
    """Generate scenes ``start_index .. start_index + num_scenes - 1`` into ``out/<split>/``.

    Scenes are independent, so they are spread over ``workers`` spawned processes (1: in this
    process). ``out/ATTRIBUTION.md`` is rewritten at the end from all scenes under ``out``.

    Args:
        config: what to generate.
        out: output root.
        num_scenes: how many scenes.
        workers: number of processes.
        start_index: index of the first scene (to extend an existing split).
        on_done: called with each scene's summary as it finishes (e.g. to advance a progress bar).

    Returns:
        The summaries, in index order.
    """
    if num_scenes < 0 or workers < 1:
        raise ValueError(
            f"generate_dataset: need num_scenes >= 0 and workers >= 1, got {num_scenes}, {workers}"
        )
    if uses_fallback(config):
        logger.warning(
            "notice: Sweet Home 3D furniture not found (set $%s or install it with "
            "`apt-get install sweethome3d-furniture`): furnishing rooms with procedural primitives",
            FURNITURE_ENV,
        )
    indices = list(range(start_index, start_index + num_scenes))
    summaries: dict[int, SceneSummary] = {}
    if workers == 1:
        for index in indices:
            summaries[index] = write_generated_scene(config, index, str(out))
            if on_done is not None:
                on_done(summaries[index])
    else:
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=_init_worker
        ) as pool:
            futures = {
                pool.submit(write_generated_scene, config, index, str(out)): index for index in indices
            }
            for future in as_completed(futures):
                summaries[futures[future]] = future.result()
                if on_done is not None:
                    on_done(summaries[futures[future]])
    write_attribution_file(Path(out))
    return [summaries[i] for i in indices]
