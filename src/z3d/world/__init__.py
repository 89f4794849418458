"""The toy world: procedural furnished rooms, assets and a CPU ray-cast renderer.

Modules: ``renderer`` (Embree ray casting: RGB, z-depth, LDI, instance ids), ``textures``,
``rooms``, ``furniture`` (Sweet Home 3D catalogue + model cache), ``primitives`` (fallback
furniture), ``layout``, ``trajectories``, ``monastery`` (optional ood scene), ``generate``,
``attribution`` and ``preview`` (contact sheets). Heavy imports stay in those modules; the
names below are resolved lazily.
"""

from __future__ import annotations

from typing import Any

__all__ = ["WorldConfig", "contact_sheet", "generate_dataset", "generate_scene"]

_LAZY = {
    "contact_sheet": "z3d.world.preview",
    "WorldConfig": "z3d.world.generate",
    "generate_dataset": "z3d.world.generate",
    "generate_scene": "z3d.world.generate",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'z3d.world' has no attribute {name!r}")
