"""7-Scenes adapter on a fixture written in 7-Scenes' native layout."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.adapters.sevenscenes import K_DEPTH, K_RGB
from z3d.data.scene import read_scene

H, W = 480, 640


def write_sequence(seq_dir, gt, *, registered: bool, depth_gt=None) -> None:
    """Frames of ``gt`` as 7-Scenes files; ``depth_gt`` overrides the depth written (metres)."""
    seq_dir.mkdir(parents=True)
    depth_m = gt.depth if depth_gt is None else depth_gt
    for i in range(gt.K.shape[0]):
        stem = seq_dir / f"frame-{i:06d}"
        Image.fromarray(gt.images[i]).save(f"{stem}.color.png")
        mm = np.round(depth_m[i] * 1000).astype(np.uint16)
        Image.fromarray(mm).save(f"{stem}.depth.proj.png" if registered else f"{stem}.depth.png")
        np.savetxt(f"{stem}.pose.txt", np.linalg.inv(gt.cam_from_world[i]), fmt="%.10e")


@pytest.fixture(scope="module")
def converted(tmp_path_factory, checks):
    """A registered test sequence (with invalid pixels) and a train sequence, converted."""
    gt = checks.make_ground_truth(K_RGB, H, W)
    root = tmp_path_factory.mktemp("7scenes_raw")
    write_sequence(root / "chess" / "seq-03", gt, registered=True)
    write_sequence(
        root / "chess" / "seq-01", checks.make_ground_truth(K_RGB, H, W, num_views=2), registered=True
    )
    (root / "chess" / "TestSplit.txt").write_text("sequence3\n")
    (root / "chess" / "TrainSplit.txt").write_text("sequence1\n")
    # Invalid codes: 65535, 0 and a value beyond the 10 m cut.
    seq = root / "chess" / "seq-03"
    expected_valid = np.ones((3, H, W), dtype=bool)
    for view, value, (r0, c0) in ((0, 65535, (10, 20)), (1, 0, (200, 300)), (2, 12000, (400, 500))):
        path = seq / f"frame-{view:06d}.depth.proj.png"
        raw = np.array(Image.open(path))
        raw[r0 : r0 + 30, c0 : c0 + 40] = value
        Image.fromarray(raw).save(path)
        expected_valid[view, r0 : r0 + 30, c0 : c0 + 40] = False
    out = tmp_path_factory.mktemp("7scenes_out")
    dirs = convert_dataset("7scenes", root, out, split="ood")
    return gt, root, dirs, expected_valid


def test_converts_test_split_to_metres(converted, checks) -> None:
    gt, _, dirs, expected_valid = converted
    assert [d.name for d in dirs] == ["7scenes_chess_seq-03"]  # TrainSplit's seq-01 left out
    scene = read_scene(dirs[0])
    assert scene.units == "m" and scene.is_metric and scene.split == "ood"
    assert scene.meta["depth_registration"] == "depth.proj.png"
    checks.matches_ground_truth(scene, gt, expected_valid=expected_valid)


def test_reprojection_consistent(converted, checks) -> None:
    scene = read_scene(converted[2][0])
    checks.reprojection_consistent(scene)


def test_train_split_reads_train_sequences(converted, tmp_path) -> None:
    dirs = convert_dataset("7scenes", converted[1], tmp_path, split="train")
    assert [d.name for d in dirs] == ["7scenes_chess_seq-01"]


def test_resize_rescales_K(converted, checks, tmp_path) -> None:
    (scene_dir,) = convert_dataset(
        "7scenes", converted[1], tmp_path, split="test", max_views=2, resolution=(120, 160)
    )
    scene = read_scene(scene_dir)
    assert scene.images.shape == (2, 120, 160, 3)
    expected_K = checks.pinhole(525 / 4, 525 / 4, (320 + 0.5) / 4 - 0.5, (240 + 0.5) / 4 - 0.5)
    np.testing.assert_allclose(scene.K[0], expected_K)
    depth_small, _ = checks.render_box(expected_K, np.linalg.inv(scene.cam_from_world[1]), 120, 160)
    valid = scene.valid[1]
    assert valid.mean() > 0.9
    np.testing.assert_allclose(scene.depth[1][valid], depth_small[valid], rtol=0.02)
    checks.reprojection_consistent(scene, rel_tol=0.03)


def test_unregistered_depth_is_resampled_into_rgb_camera(tmp_path, checks) -> None:
    gt = checks.make_ground_truth(K_RGB, H, W, num_views=2)
    depth_cam = np.stack([checks.render_box(K_DEPTH, np.linalg.inv(T), H, W)[0] for T in gt.cam_from_world])
    root = tmp_path / "raw"
    write_sequence(root / "office" / "seq-01", gt, registered=False, depth_gt=depth_cam)
    with pytest.warns(UserWarning, match="depth.proj.png"):
        (scene_dir,) = convert_dataset("7scenes", root, tmp_path / "out")
    scene = read_scene(scene_dir)
    assert scene.split == "ood"  # 7-Scenes' default split
    assert scene.meta["depth_registration"] == "shared_centre_resample"
    valid = scene.valid
    assert 0.7 < valid.mean() < 0.9  # the depth camera's narrower view leaves a border empty
    assert not valid[:, :, :5].any() and not valid[:, :5, :].any()
    np.testing.assert_allclose(scene.depth[valid], gt.depth[valid], rtol=0.01)
    checks.reprojection_consistent(scene, rel_tol=0.02)


def test_missing_pose_names_file(converted, tmp_path) -> None:
    import shutil

    root = tmp_path / "raw"
    shutil.copytree(converted[1], root)
    (root / "chess" / "seq-03" / "frame-000001.pose.txt").unlink()
    with pytest.raises(FileNotFoundError, match="frame-000001.pose.txt"):
        convert_dataset("7scenes", root, tmp_path / "out")


def test_wrong_depth_shape_names_file(converted, tmp_path) -> None:
    import shutil

    root = tmp_path / "raw"
    shutil.copytree(converted[1], root)
    path = root / "chess" / "seq-03" / "frame-000002.depth.proj.png"
    Image.fromarray(np.ones((240, 320), dtype=np.uint16)).save(path)
    with pytest.raises(ValueError, match="frame-000002.depth.proj.png"):
        convert_dataset("7scenes", root, tmp_path / "out")
    Image.fromarray(np.ones((480, 640), dtype=np.uint8)).save(path)  # 8-bit: not a depth PNG
    with pytest.raises(ValueError, match="16-bit"):
        convert_dataset("7scenes", root, tmp_path / "out")
