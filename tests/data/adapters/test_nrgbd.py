"""NRGBD adapter on a fixture written in Neural RGB-D's native layout (OpenGL poses, mm depth)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.scene import read_scene

H, W = 120, 160
FOCAL = (W / 2) / np.tan(np.pi / 6)  # 60 degree horizontal field of view
GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def converted(tmp_path_factory, checks):
    """A scene whose frame 1 has a NaN pose; the other three are the ground-truth views."""
    gt = checks.make_ground_truth(checks.pinhole(FOCAL, FOCAL, (W - 1) / 2, (H - 1) / 2), H, W)
    scene_dir = tmp_path_factory.mktemp("nrgbd_raw") / "green_room"
    (scene_dir / "images").mkdir(parents=True)
    (scene_dir / "depth").mkdir()
    (scene_dir / "focal.txt").write_text(f"{float(FOCAL)!r}\n")
    frames = [0, 2, 3]  # ground-truth view k is frame frames[k]
    blocks = [np.full((4, 4), np.nan)] * 4
    expected_valid = np.ones((3, H, W), dtype=bool)
    for k, frame in enumerate(frames):
        blocks[frame] = np.linalg.inv(gt.cam_from_world[k]) @ GL_FLIP  # camera-to-world, OpenGL axes
        mm = np.round(gt.depth[k] * 1000).astype(np.uint16)
        mm[5:15, 10:30] = 0 if k != 1 else 15000  # invalid: 0, and 15 m > the 10 m cut
        expected_valid[k, 5:15, 10:30] = False
        Image.fromarray(gt.images[k]).save(scene_dir / "images" / f"img{frame}.png")
        Image.fromarray(mm).save(scene_dir / "depth" / f"depth{frame}.png")
    Image.fromarray(gt.images[0]).save(scene_dir / "images" / "img1.png")  # frame with the NaN pose
    (scene_dir / "poses.txt").write_text(
        "\n".join(" ".join(f"{x:.12g}" for x in row) for b in blocks for row in b) + "\n"
    )
    dirs = convert_dataset("nrgbd", scene_dir.parent, tmp_path_factory.mktemp("nrgbd_out"), split="ood")
    return gt, scene_dir, dirs, expected_valid


def test_converts_opengl_poses_and_mm_depth(converted, checks) -> None:
    gt, _, dirs, expected_valid = converted
    (scene_dir,) = dirs
    scene = read_scene(scene_dir)
    assert scene.name == "nrgbd_green_room" and scene.units == "m"
    assert scene.meta["view_names"] == ["000000", "000002", "000003"]  # NaN pose dropped
    checks.matches_ground_truth(scene, gt, expected_valid=expected_valid)


def test_reprojection_consistent(converted, checks) -> None:
    checks.reprojection_consistent(read_scene(converted[2][0]))


def test_missing_depth_names_file(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[1], root / "green_room")
    (root / "green_room" / "depth" / "depth3.png").unlink()
    with pytest.raises(FileNotFoundError, match="depth3.png"):
        convert_dataset("nrgbd", root, tmp_path / "out")


def test_bad_poses_file_names_file(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[1], root / "green_room")
    poses = root / "green_room" / "poses.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:-1]) + "\n")  # 15 rows
    with pytest.raises(ValueError, match="poses.txt"):
        convert_dataset("nrgbd", root, tmp_path / "out")


def test_depth_of_wrong_size_names_file(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[1], root / "green_room")
    Image.fromarray(np.ones((H // 2, W // 2), np.uint16)).save(root / "green_room" / "depth" / "depth2.png")
    with pytest.raises(ValueError, match="depth2.png: depth: shape"):
        convert_dataset("nrgbd", root, tmp_path / "out")
