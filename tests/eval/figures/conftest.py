"""Synthetic prediction records for the figure, export and ``z3d figures`` tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from z3d.eval.records import PredictionRecord, save_record

H = W = 28
NUM_TARGETS = 2


def make_record(sample_id: str, *, seed: int, with_std: bool = True) -> PredictionRecord:
    """A tilted plane with a box in front of it, seen by 2 target cameras; Z3D smooth, DD spiky.

    Shapes:
        source_images [1, 3, H, W]; target_images [2, 3, H, W]; depths [2, H, W].
    """
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    plane = 3.0 + 0.02 * v  # [H, W]
    box = (slice(8, 18), slice(10, 20))
    gt = np.stack([plane, plane + 0.1]).copy()  # [2, H, W]
    gt[:, box[0], box[1]] = 2.0
    valid = np.ones_like(gt, dtype=bool)
    valid[:, :3, :3] = False  # a hole without GT
    gt[~valid] = 0.0
    K = np.tile(np.array([[30.0, 0, 13.5], [0, 30.0, 13.5], [0, 0, 1]], np.float32), (NUM_TARGETS, 1, 1))
    cam_from_world = np.tile(np.eye(4, dtype=np.float32), (NUM_TARGETS, 1, 1))
    cam_from_world[1, 0, 3] = 0.2  # second target 0.2 to the side
    z3d = np.where(valid, gt, 3.0) + 0.01 * rng.standard_normal(gt.shape).astype(np.float32)
    dd = np.where(valid, gt, 3.0) + 0.2 * (rng.random(gt.shape) < 0.05)  # sparse spikes
    images = rng.random((NUM_TARGETS + 1, 3, H, W)).astype(np.float32)
    return PredictionRecord(
        source_images=images[:1],
        target_images=images[1:],
        gt_depth=gt,
        gt_valid=valid,
        K=K,
        cam_from_world=cam_from_world,
        depth={"Z3D": z3d.astype(np.float32), "DD": dd.astype(np.float32)},
        std={"Z3D": np.full_like(gt, 0.02)} if with_std else {},
        meta={"sample_id": sample_id},
    )


@pytest.fixture
def records() -> list[PredictionRecord]:
    return [make_record("scene-a", seed=0), make_record("scene-b", seed=1)]


@pytest.fixture
def eval_dir(tmp_path: Path, records: list[PredictionRecord]) -> Path:
    """``EVAL_DIR`` with ``predictions/<sample>.npz`` as the evaluation runner writes them."""
    for record in records:
        save_record(tmp_path / "eval" / "predictions" / f"{record.sample_id}.npz", record)
    return tmp_path / "eval"
