"""Model bundles: one 3DFM and the Z3D / DD / LVSM models trained on its features, in one directory.

A bundle stores the frozen backbone once and every model beside it::

    bundle.json          {"format": "z3d-bundle", "format_version": 1, "models": {...}, ...}
    backbone/            config.json + model.safetensors (the 3DFM)
    z3d_1to1/ z3d_2to4/  Z3D pipelines without their own backbone/ (stage 1, stage 2)
    dd_1to1/ dd_2to4/    Depth Diffusion models (stage 1, stage 2)
    lvsm/                the LVSM view synthesiser

Models a bundle lacks are simply absent from ``models``; a protocol whose stage is missing
uses the other stage's model (:mod:`z3d.eval.loading`). The package ships one bundle, the
embedded default ``toy`` (``z3d/assets/toy``): the final (stage-2) Z3D and DD, LVSM and the
3DFM, which ``Z3DPipeline.from_pretrained("toy")`` loads. :func:`write_bundle` makes a bundle
from training runs, optionally casting the weights to float16.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import torch

from z3d.utils.io import atomic_dir, read_json_object

__all__ = [
    "BUNDLE_NAME",
    "NAMED_PIPELINES",
    "ModelBundle",
    "bundled_path",
    "read_bundle",
    "resolve_bundle",
    "resolve_pipeline",
    "write_bundle",
]

BUNDLE_NAME = "bundle.json"
BUNDLE_FORMAT = "z3d-bundle"
BACKBONE_DIR = "backbone"
MODEL_KEYS = ("z3d_1to1", "z3d_2to4", "dd_1to1", "dd_2to4", "lvsm")
# name -> (bundle, model key)
NAMED_PIPELINES = {"toy": ("toy", "z3d_2to4")}
NAMED_BUNDLES = ("toy",)


def bundled_path(name: str) -> Path:
    """Where the package keeps the bundle ``name`` (it may not exist in a source checkout)."""
    if name not in NAMED_BUNDLES:
        raise ValueError(f"bundle name: {name!r} is not one of {NAMED_BUNDLES}")
    return Path(str(files("z3d") / "assets" / name))


@dataclass(frozen=True, kw_only=True)
class ModelBundle:
    """A read bundle: its directory and which models it has (paths, nothing loaded yet)."""

    root: Path
    models: dict[str, Path]
    info: dict[str, Any]

    @property
    def backbone_dir(self) -> Path:
        return self.root / BACKBONE_DIR

    def model_dir(self, key: str) -> Path:
        if key not in self.models:
            raise KeyError(f"{self.root / BUNDLE_NAME}: no model {key!r} (has {sorted(self.models)})")
        return self.models[key]


def read_bundle(root: str | Path) -> ModelBundle:
    """Read ``bundle.json``; errors name the file and field."""
    root = Path(root)
    path = root / BUNDLE_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a model bundle (no {BUNDLE_NAME})")
    payload = read_json_object(path)
    if payload.get("format") != BUNDLE_FORMAT:
        raise ValueError(f"{path}: field 'format' must be {BUNDLE_FORMAT!r}")
    models = payload.get("models")
    if not isinstance(models, dict):
        raise ValueError(f"{path}: field 'models' must be an object")
    unknown = sorted(set(models) - set(MODEL_KEYS))
    if unknown:
        raise ValueError(f"{path}: field 'models' has unknown keys {unknown} (known: {MODEL_KEYS})")
    if not (root / BACKBONE_DIR / "config.json").is_file():
        raise FileNotFoundError(f"{root / BACKBONE_DIR / 'config.json'}: the bundle's backbone is missing")
    resolved = {}
    for key, rel in models.items():
        directory = root / rel
        if not (directory / "config.json").is_file():
            raise FileNotFoundError(f"{directory / 'config.json'}: model {key!r} of {path} is missing")
        resolved[key] = directory
    return ModelBundle(root=root, models=resolved, info=payload)


def resolve_bundle(path_or_name: str | Path) -> ModelBundle:
    """A bundle from a directory, or a named one shipped with the package (``toy``)."""
    path = Path(path_or_name)
    if not path.exists() and str(path_or_name) in NAMED_BUNDLES:
        path = bundled_path(str(path_or_name))
        if not (path / BUNDLE_NAME).is_file():
            raise FileNotFoundError(f"{path}: the bundled '{path_or_name}' models are not installed here")
    return read_bundle(path)


def resolve_pipeline(path_or_name: str | Path) -> tuple[Path, Path]:
    """``(pipeline directory, backbone directory)`` of a saved pipeline, a bundle member or a name.

    A pipeline directory normally holds its own ``backbone/``; a bundle member (a directory
    inside a bundle) uses the bundle's.
    """
    path = Path(path_or_name)
    if not path.exists() and str(path_or_name) in NAMED_PIPELINES:
        name, key = NAMED_PIPELINES[str(path_or_name)]
        bundle = resolve_bundle(name)
        return bundle.model_dir(key), bundle.backbone_dir
    if (path / BACKBONE_DIR / "config.json").is_file():
        return path, path / BACKBONE_DIR
    if (path.parent / BUNDLE_NAME).is_file():
        return path, read_bundle(path.parent).backbone_dir
    if not path.exists():
        known = ", ".join(sorted(NAMED_PIPELINES))
        raise FileNotFoundError(f"{path}: no such pipeline directory (or a name: {known})")
    return path, path / BACKBONE_DIR  # read_pipeline_config reports what is missing


def _copy_weights(src: Path, dst: Path, *, dtype: torch.dtype | None) -> None:
    """Copy ``config.json`` + ``model.safetensors`` (floating tensors cast to ``dtype``)."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    dst.mkdir(parents=True)
    shutil.copy2(src / "config.json", dst / "config.json")
    weights = src / "model.safetensors"
    with safe_open(str(weights), framework="pt") as f:
        metadata = f.metadata() or {}
        state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not a mapping)
    if dtype is not None:
        state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    save_file(state, str(dst / "model.safetensors"), metadata=metadata)


def write_bundle(
    out: str | Path,
    *,
    backbone: str | Path,
    models: dict[str, str | Path],
    dtype: torch.dtype | None = torch.float16,
    info: dict[str, Any] | None = None,
    edit_config: Callable[[str, dict[str, Any]], dict[str, Any]] | None = None,
) -> ModelBundle:
    """Make a bundle from a backbone directory and model directories, atomically.

    Args:
        out: the bundle directory (replaced when it exists).
        backbone: a z3d backbone directory.
        models: ``{key: directory}`` with keys from ``MODEL_KEYS``; Z3D pipeline directories
            are stored without their ``backbone/``.
        dtype: cast floating weights to this (None keeps them).
        info: extra provenance saved in ``bundle.json``.
        edit_config: ``(key, config) -> config`` applied to each model's ``config.json`` as it
            is written (e.g. :func:`z3d.pipeline.set_z3d_options`); an error leaves nothing behind.
    """
    unknown = sorted(set(models) - set(MODEL_KEYS))
    if unknown:
        raise ValueError(f"models: unknown keys {unknown} (known: {MODEL_KEYS})")
    with atomic_dir(out) as tmp:
        _copy_weights(Path(backbone), tmp / BACKBONE_DIR, dtype=dtype)
        for key, directory in models.items():
            _copy_weights(Path(directory), tmp / key, dtype=dtype)
            if edit_config is not None:
                config_path = tmp / key / "config.json"
                edited = edit_config(key, read_json_object(config_path))
                config_path.write_text(json.dumps(edited, indent=2) + "\n")
        payload = {
            "format": BUNDLE_FORMAT,
            "format_version": 1,
            "models": {key: key for key in models},
            "dtype": str(dtype).removeprefix("torch.") if dtype is not None else "as trained",
            **(info or {}),
        }
        (tmp / BUNDLE_NAME).write_text(json.dumps(payload, indent=2) + "\n")
    return read_bundle(out)
