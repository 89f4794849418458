"""Tests for z3d.eval.records: the saved-prediction ``.npz`` round trip and its errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from z3d.eval.records import PredictionRecord, load_record, save_record


def _record(num_targets: int = 2, H: int = 6, W: int = 5) -> PredictionRecord:
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, (num_targets, H, W)).astype(np.float32)
    return PredictionRecord(
        source_images=rng.random((1, 3, H, W)).astype(np.float32),
        target_images=rng.random((num_targets, 3, H, W)).astype(np.float32),
        gt_depth=depth,
        gt_valid=depth > 1.5,
        K=np.tile(np.eye(3, dtype=np.float32), (num_targets, 1, 1)),
        cam_from_world=np.tile(np.eye(4, dtype=np.float32), (num_targets, 1, 1)),
        depth={"Z3D": depth + 0.1, "LVSM+3DFM": depth * 1.1, "3DFM oracle": depth},
        std={"Z3D": np.full_like(depth, 0.05)},
        expected_error={"Z3D": np.full_like(depth, 0.07)},
        rgb={"LVSM+3DFM": rng.random((num_targets, 3, H, W)).astype(np.float32)},
        meta={"sample_id": "co3d/apple/12", "num_sources": 1},
    )


def test_smoke(tmp_path):
    record = _record()
    assert save_record(tmp_path / "r.npz", record) == tmp_path / "r.npz"
    assert load_record(tmp_path / "r.npz").sample_id == "co3d/apple/12"


@pytest.mark.parametrize("num_targets", [1, 3])
def test_roundtrip(num_targets, tmp_path):
    record = _record(num_targets)
    back = load_record(save_record(tmp_path / "sub" / "r.npz", record))
    for f in ("source_images", "target_images", "gt_depth", "gt_valid", "K", "cam_from_world"):
        np.testing.assert_array_equal(getattr(back, f), getattr(record, f), err_msg=f)
    assert back.gt_valid.dtype == bool
    for group in ("depth", "std", "expected_error", "rgb"):
        ours, theirs = getattr(back, group), getattr(record, group)
        assert sorted(ours) == sorted(theirs), group
        for name in theirs:
            np.testing.assert_array_equal(ours[name], theirs[name])
    assert back.meta == record.meta
    assert sorted(back.methods) == sorted(record.methods)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["r.npz"]  # no temp file left


def test_default_sample_id(tmp_path):
    record = dataclasses.replace(_record(), meta={})
    assert load_record(save_record(tmp_path / "r.npz", record)).sample_id == "sample"


def _write_npz(path, record: PredictionRecord, *, drop: str | None = None, **overrides) -> None:
    arrays = {
        "source_images": record.source_images,
        "target_images": record.target_images,
        "gt_depth": record.gt_depth,
        "gt_valid": record.gt_valid,
        "K": record.K,
        "cam_from_world": record.cam_from_world,
        "pred__Z3D": record.depth["Z3D"],
        **overrides,
    }
    arrays.pop(drop, None)
    np.savez(path, **arrays)


def test_raises(tmp_path):
    record = _record()
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        load_record(tmp_path / "missing.npz")
    (tmp_path / "text.npz").write_text("not an npz")
    with pytest.raises(ValueError, match="text.npz"):
        load_record(tmp_path / "text.npz")
    _write_npz(tmp_path / "nok.npz", record, drop="K")
    with pytest.raises(ValueError, match=r"missing keys \['K'\]"):
        load_record(tmp_path / "nok.npz")
    _write_npz(tmp_path / "nopred.npz", record, drop="pred__Z3D")
    with pytest.raises(ValueError, match="no pred__"):
        load_record(tmp_path / "nopred.npz")
    _write_npz(tmp_path / "shape.npz", record, **{"pred__Z3D": record.depth["Z3D"][:, :-1]})
    with pytest.raises(ValueError, match="pred__Z3D has shape"):
        load_record(tmp_path / "shape.npz")
    bad_name = dataclasses.replace(record, depth={"a__b": record.gt_depth})
    with pytest.raises(ValueError, match="a__b"):
        save_record(tmp_path / "bad.npz", bad_name)
    assert not (tmp_path / "bad.npz").exists()
