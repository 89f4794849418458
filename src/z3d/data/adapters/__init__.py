"""Dataset adapters: eight datasets' native layouts into the common scene format.

``ADAPTERS`` maps the dataset names accepted by ``z3d data convert NAME`` to adapter classes;
:func:`convert_dataset` converts every scene of one split and writes it with
:func:`z3d.data.scene.write_scene`. The layouts each adapter expects are described in its
module docstring and in ``docs/data.md``.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import cast

from z3d.data.adapters.base import Adapter, SkipScene, Split
from z3d.data.adapters.dtu import DTUAdapter
from z3d.data.adapters.hm3d import HM3DAdapter
from z3d.data.adapters.hypersim import HypersimAdapter
from z3d.data.adapters.megadepth import MegaDepthAdapter
from z3d.data.adapters.nrgbd import NRGBDAdapter
from z3d.data.adapters.replica import ReplicaAdapter
from z3d.data.adapters.sevenscenes import SevenScenesAdapter
from z3d.data.adapters.taskonomy import TaskonomyAdapter
from z3d.data.scene import SPLITS, write_scene

__all__ = ["ADAPTERS", "Adapter", "SkipScene", "convert_dataset", "get_adapter"]

ADAPTERS: dict[str, type[Adapter]] = {
    "megadepth": MegaDepthAdapter,
    "hypersim": HypersimAdapter,
    "taskonomy": TaskonomyAdapter,
    "replica": ReplicaAdapter,
    "hm3d": HM3DAdapter,
    "dtu": DTUAdapter,
    "7scenes": SevenScenesAdapter,
    "nrgbd": NRGBDAdapter,
}
# Spellings people use for the same dataset (not listed in ADAPTERS so help text stays short).
_ALIASES = {
    "sevenscenes": "7scenes",
    "seven_scenes": "7scenes",
    "7-scenes": "7scenes",
    "neural_rgbd": "nrgbd",
}


def get_adapter(name: str) -> Adapter:
    """A fresh adapter for dataset ``name`` (case-insensitive; see ``ADAPTERS``)."""
    key = _ALIASES.get(name.lower(), name.lower())
    if key not in ADAPTERS:
        raise ValueError(f"dataset: unknown {name!r}; expected one of {sorted(ADAPTERS)}")
    return ADAPTERS[key]()


def convert_dataset(
    name: str,
    src: Path,
    out: Path,
    *,
    split: str | None = None,
    max_scenes: int | None = None,
    max_views: int | None = None,
    resolution: tuple[int, int] | None = None,
    overwrite: bool = False,
) -> list[Path]:
    """Convert the raw scenes of one dataset split and write them under ``out/<split>/``.

    Args:
        name: Dataset name (a key of ``ADAPTERS``).
        src: Root of the raw dataset, laid out as the dataset ships it (see docs/data.md).
        out: Output root; each scene goes to ``out/<split>/<dataset>_<scene id>/``.
        split: Output split (``train``, ``test`` or ``ood``; default: the dataset's own, ``train``
            for MegaDepth, Hypersim, Taskonomy, Replica and HM3D, ``ood`` for DTU, 7-Scenes and
            NRGBD). Where the raw data ships a split file it also picks the raw partition read
            (``train`` -> train, ``test``/``ood`` -> test).
        max_scenes: Convert at most this many scenes (the first ones in sorted order).
        max_views: Keep at most this many views per scene, evenly spaced.
        resolution: Output ``(H, W)``; ``None`` keeps the native size.
        overwrite: replace scenes that already exist under ``out/<split>/`` (default: refuse
            before converting anything; new scenes beside existing ones are fine).

    Returns:
        The written scene directories, in order.

    Raises:
        FileNotFoundError: ``src`` or a raw file is missing (named in the message).
        ValueError: bad arguments, or a malformed raw file (named in the message).
    """
    adapter = get_adapter(name)
    if split is None:
        split = adapter.info.default_split
    if split not in SPLITS:
        raise ValueError(f"split: {split!r} is not one of {SPLITS}")
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: raw dataset directory missing")
    if max_scenes is not None and max_scenes <= 0:
        raise ValueError(f"max_scenes: must be positive, got {max_scenes}")
    raw_split = cast(Split, split)
    scene_ids = adapter.list_scenes(src, split=raw_split)
    if not scene_ids:
        raise FileNotFoundError(f"{src}: no {adapter.info.dataset} scenes for split {split!r} found")
    planned = scene_ids if max_scenes is None else scene_ids[:max_scenes]
    existing = [n for n in (adapter.scene_name(s) for s in planned) if (Path(out) / split / n).exists()]
    if existing and not overwrite:
        shown = ", ".join(existing[:3]) + (", ..." if len(existing) > 3 else "")
        raise ValueError(
            f"--out: {Path(out) / split} already holds {len(existing)} of these scenes ({shown}); "
            "pass --overwrite to replace them"
        )
    written: list[Path] = []
    for scene_id in scene_ids:
        if max_scenes is not None and len(written) >= max_scenes:
            break
        try:
            scene = adapter.load_scene(
                src, scene_id, split=raw_split, max_views=max_views, resolution=resolution
            )
        except SkipScene as err:
            warnings.warn(f"{adapter.info.dataset}: skipping scene {scene_id!r}: {err}", stacklevel=2)
            continue
        if (Path(out) / split / scene.name).exists() and not overwrite:
            raise ValueError(
                f"--out: {Path(out) / split / scene.name} already exists (pass --overwrite to replace it)"
            )
        written.append(write_scene(scene, Path(out)))
    return written
