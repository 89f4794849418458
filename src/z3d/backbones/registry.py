"""The registry of backbone architectures: one entry per loadable 3DFM family.

Each entry names its config class, model class, full-size preset, the upstream key remap
and the upstream prefixes z3d deliberately does not build.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BackboneSpec:
    """How to build and load one architecture."""

    name: str
    config_cls: type
    model_cls: type
    preset: Callable[[], object]
    remap: Callable[[dict[str, torch.Tensor]], dict[str, torch.Tensor]] | None = None
    drop_prefixes: tuple[str, ...] = ()


def _vggt() -> BackboneSpec:
    from z3d.backbones.vggt import VGGT, VGGTConfig, vggt_1b_config

    return BackboneSpec("vggt_1b", VGGTConfig, VGGT, vggt_1b_config, drop_prefixes=("track_head.",))


def _vggt_toy() -> BackboneSpec:
    from z3d.backbones.vggt import VGGT, VGGTConfig, vggt_toy_config

    return BackboneSpec("vggt_toy", VGGTConfig, VGGT, vggt_toy_config)


def _worldmirror() -> BackboneSpec:
    from z3d.backbones import worldmirror as wm

    return BackboneSpec(
        "worldmirror",
        wm.WorldMirrorConfig,
        wm.WorldMirror,
        wm.worldmirror_config,
        remap=wm.worldmirror_remap,
        drop_prefixes=wm.WORLDMIRROR_DROP_PREFIXES,
    )


def _vggt_omega() -> BackboneSpec:
    from z3d.backbones import vggt_omega as om

    return BackboneSpec(
        "vggt_omega",
        om.VGGTOmegaConfig,
        om.VGGTOmega,
        om.vggt_omega_config,
        drop_prefixes=om.OMEGA_DROP_PREFIXES,
    )


# Factories, so that importing the registry imports no model code.
BACKBONES: dict[str, Callable[[], BackboneSpec]] = {
    "vggt_1b": _vggt,
    "vggt": _vggt,
    "vggt_toy": _vggt_toy,
    "worldmirror": _worldmirror,
    "vggt_omega": _vggt_omega,
}


def get_spec(name: str) -> BackboneSpec:
    """The spec of a registered architecture; a clear error lists the known names."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone architecture {name!r}; known: {sorted(BACKBONES)}")
    return BACKBONES[name]()
