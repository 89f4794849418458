"""Replica adapter on a fixture in the NICE-SLAM render layout (traj.txt, depth / 6553.5)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.scene import read_scene

H, W = 68, 120
SCALE = 6553.5
CAMERA = {"camera": {"w": W, "h": H, "fx": 60.0, "fy": 60.0, "cx": 59.5, "cy": 33.5, "scale": SCALE}}


def write_replica(scene_dir, gt, *, cam_params: bool = True) -> None:
    (scene_dir / "results").mkdir(parents=True)
    for i in range(gt.K.shape[0]):
        Image.fromarray(gt.images[i]).save(
            scene_dir / "results" / f"frame{i:06d}.jpg", quality=95, subsampling=0
        )
        Image.fromarray(np.round(gt.depth[i] * SCALE).astype(np.uint16)).save(
            scene_dir / "results" / f"depth{i:06d}.png"
        )
    np.savetxt(scene_dir / "traj.txt", np.linalg.inv(gt.cam_from_world).reshape(-1, 16), fmt="%.12e")
    if cam_params:
        (scene_dir.parent / "cam_params.json").write_text(json.dumps(CAMERA))


@pytest.fixture(scope="module")
def converted(tmp_path_factory, checks):
    c = CAMERA["camera"]
    gt = checks.make_ground_truth(checks.pinhole(c["fx"], c["fy"], c["cx"], c["cy"]), H, W)
    root = tmp_path_factory.mktemp("replica_raw")
    write_replica(root / "room0", gt)
    dirs = convert_dataset("replica", root, tmp_path_factory.mktemp("replica_out"), split="train")
    return gt, root, dirs


def test_converts_depth_scale_and_opencv_poses(converted, checks) -> None:
    gt, _, (scene_dir,) = converted
    scene = read_scene(scene_dir)
    assert scene.split == "train" and scene.units == "m" and scene.is_metric
    # 1 / 6553.5 m quantisation; JPEG colour is approximate.
    checks.matches_ground_truth(
        scene, gt, depth_rtol=1e-4, image_mean_atol=3, expected_valid=np.ones_like(gt.depth, bool)
    )


def test_reprojection_consistent(converted, checks) -> None:
    checks.reprojection_consistent(read_scene(converted[2][0]))


def test_zero_depth_is_invalid(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[1], root)
    path = root / "room0" / "results" / "depth000001.png"
    raw = np.array(Image.open(path))
    raw[:10, :10] = 0
    Image.fromarray(raw).save(path)
    (scene_dir,) = convert_dataset("replica", root, tmp_path / "out")
    scene = read_scene(scene_dir)
    assert not scene.valid[1, :10, :10].any() and scene.valid[1, 10:, 10:].all()


def test_default_intrinsics_reject_other_sizes(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[1], root)
    (root / "cam_params.json").unlink()  # the published 1200x680 intrinsics would be wrong here
    with pytest.raises(ValueError, match="frame000000.jpg"):
        convert_dataset("replica", root, tmp_path / "out")


def test_short_trajectory_names_file(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[1], root)
    traj = root / "room0" / "traj.txt"
    traj.write_text("\n".join(traj.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(ValueError, match="traj.txt"):
        convert_dataset("replica", root, tmp_path / "out")


def test_depth_scale_defaults_to_6553_5(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[1], root)
    camera = {"camera": {k: v for k, v in CAMERA["camera"].items() if k != "scale"}}
    (root / "cam_params.json").write_text(json.dumps(camera))
    (scene_dir,) = convert_dataset("replica", root, tmp_path / "out")
    np.testing.assert_array_equal(read_scene(scene_dir).depth, read_scene(converted[2][0]).depth)
