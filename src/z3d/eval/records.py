"""Saved predictions of one evaluation sample: the input of ``z3d figures`` and the demo's exports.

The evaluation runner (:mod:`z3d.eval.runner`) writes one ``.npz`` per kept sample under
``OUT/predictions/``; the figure makers read them back without rerunning any model.

Keys of the file (all numpy arrays; ``<m>`` a method name such as ``Z3D``):

- ``source_images`` [S_src, 3, H, W] float32 RGB in [0, 1];
- ``target_images`` [S_tgt, 3, H, W] float32 RGB in [0, 1] (the real target photographs);
- ``gt_depth`` [S_tgt, H, W] float32 z-depth (0 = invalid) and ``gt_valid`` [S_tgt, H, W] bool;
- ``K`` [S_tgt, 3, 3] GT target intrinsics (pixels) and ``cam_from_world`` [S_tgt, 4, 4]
  GT target poses (OpenCV);
- ``pred__<m>`` [S_tgt, H, W] float32: the method's depth after the per-view alignment of the
  depth metrics (DECISIONS §13), so it is in GT units;
- ``std__<m>`` [S_tgt, H, W] float32 (optional): the per-pixel std over several samples,
  scaled by the same alignment;
- ``experr__<m>`` [S_tgt, H, W] float32 (optional): the method's learnt expected |error| per
  pixel (Z3D's error head, ``Z3DPrediction.depth_error``), scaled by the same alignment;
- ``rgb__<m>`` [S_tgt, 3, H, W] float32 (optional): an image the method synthesised (LVSM);
- ``meta_json``: a 0-d string array with the sample's metadata as JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from z3d.utils.io import atomic_path

__all__ = ["PredictionRecord", "load_record", "save_record"]

_PRED, _STD, _EXPERR, _RGB = "pred__", "std__", "experr__", "rgb__"


@dataclass(frozen=True, kw_only=True)
class PredictionRecord:
    """One sample's inputs, ground truth and every method's aligned prediction.

    Shapes:
        source_images [S_src, 3, H, W]; target_images [S_tgt, 3, H, W]; gt_depth, gt_valid
        [S_tgt, H, W]; K [S_tgt, 3, 3]; cam_from_world [S_tgt, 4, 4]; each of ``depth``,
        ``std``, ``expected_error`` [S_tgt, H, W]; each of ``rgb`` [S_tgt, 3, H, W].
    """

    source_images: np.ndarray
    target_images: np.ndarray
    gt_depth: np.ndarray
    gt_valid: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    depth: dict[str, np.ndarray]
    std: dict[str, np.ndarray] = field(default_factory=dict)
    expected_error: dict[str, np.ndarray] = field(default_factory=dict)
    rgb: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def methods(self) -> list[str]:
        return list(self.depth)

    @property
    def sample_id(self) -> str:
        return str(self.meta.get("sample_id", "sample"))


def save_record(path: str | Path, record: PredictionRecord) -> Path:
    """Write ``record`` to ``path`` (``.npz``, compressed) atomically."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "source_images": record.source_images.astype(np.float32),
        "target_images": record.target_images.astype(np.float32),
        "gt_depth": record.gt_depth.astype(np.float32),
        "gt_valid": record.gt_valid.astype(bool),
        "K": record.K.astype(np.float32),
        "cam_from_world": record.cam_from_world.astype(np.float32),
        "meta_json": np.array(json.dumps(record.meta, default=str)),
    }
    groups = ((_PRED, record.depth), (_STD, record.std), (_EXPERR, record.expected_error), (_RGB, record.rgb))
    for prefix, group in groups:
        for name, value in group.items():
            if "__" in name:
                raise ValueError(f"record method name {name!r}: must not contain '__'")
            arrays[prefix + name] = np.asarray(value, dtype=np.float32)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def load_record(path: str | Path) -> PredictionRecord:
    """Read a record written by :func:`save_record`; errors name the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such prediction record")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises many types for a damaged header (it parses it as Python)
        raise ValueError(f"{path}: not a readable .npz prediction record ({err})") from err
    with data:
        keys = set(data.files)
        required = ("source_images", "target_images", "gt_depth", "gt_valid", "K", "cam_from_world")
        missing = [k for k in required if k not in keys]
        if missing:
            raise ValueError(f"{path}: missing keys {missing}")
        groups: dict[str, dict[str, np.ndarray]] = {_PRED: {}, _STD: {}, _EXPERR: {}, _RGB: {}}
        for key in sorted(keys):
            for prefix, group in groups.items():
                if key.startswith(prefix):
                    group[key[len(prefix) :]] = data[key]
        if not groups[_PRED]:
            raise ValueError(f"{path}: no pred__<method> arrays")
        meta = json.loads(str(data["meta_json"])) if "meta_json" in keys else {}
        record = PredictionRecord(
            **{k: data[k] for k in required},
            depth=groups[_PRED],
            std=groups[_STD],
            expected_error=groups[_EXPERR],
            rgb=groups[_RGB],
            meta=meta,
        )
    expected = record.gt_depth.shape
    for name, value in record.depth.items():
        if value.shape != expected:
            raise ValueError(f"{path}: pred__{name} has shape {value.shape}, gt_depth {expected}")
    return record
