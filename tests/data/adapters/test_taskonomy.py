"""Taskonomy adapter on a fixture in Taskonomy's per-building layout (Euler sxyz, Blender axes)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.scene import read_scene

S = 64  # square images, as Taskonomy's
FOV = np.deg2rad(75.0)
GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def euler_sxyz_from_rotation(R: np.ndarray) -> list[float]:
    """Angles (a, b, c) with R = Rz(c) Ry(b) Rx(a) (static x, y, z); b away from +-pi/2."""
    b = -np.arcsin(np.clip(R[2, 0], -1, 1))
    a = np.arctan2(R[2, 1], R[2, 2])
    c = np.arctan2(R[1, 0], R[0, 0])
    return [float(a), float(b), float(c)]


def write_building(root, gt, *, omnidata: bool = False, building: str = "allensville") -> None:
    def domain(name):
        path = root / name / "taskonomy" / building if omnidata else root / building / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    rgb, depth, info = domain("rgb"), domain("depth_zbuffer"), domain("point_info")
    for i in range(gt.K.shape[0]):
        stem = f"point_{i}_view_{2 * i}"
        world_from_cam_gl = np.linalg.inv(gt.cam_from_world[i]) @ GL_FLIP
        doc = {
            "camera_location": world_from_cam_gl[:3, 3].tolist(),
            "camera_rotation_final": euler_sxyz_from_rotation(world_from_cam_gl[:3, :3]),
            "field_of_view_rads": FOV,
            "point_uuid": str(i),
        }
        (info / f"{stem}_domain_fixatedpose.json").write_text(json.dumps(doc))
        Image.fromarray(gt.images[i]).save(rgb / f"{stem}_domain_rgb.png")
        raw = np.round(gt.depth[i] * 512).astype(np.uint16)
        raw[:6, :6] = 65535  # no geometry
        Image.fromarray(raw).save(depth / f"{stem}_domain_depth_zbuffer.png")


@pytest.fixture(scope="module")
def gt(checks):
    f = (S / 2) / np.tan(FOV / 2)
    return checks.make_ground_truth(checks.pinhole(f, f, (S - 1) / 2, (S - 1) / 2), S, S)


@pytest.fixture(scope="module")
def converted(tmp_path_factory, gt):
    root = tmp_path_factory.mktemp("taskonomy_raw")
    write_building(root, gt)
    return root, convert_dataset("taskonomy", root, tmp_path_factory.mktemp("taskonomy_out"), split="train")


def _expected_valid(gt) -> np.ndarray:
    valid = np.ones(gt.depth.shape, dtype=bool)
    valid[:, :6, :6] = False
    return valid


def test_converts_euler_poses_and_512_units(converted, gt, checks) -> None:
    _, (scene_dir,) = converted
    scene = read_scene(scene_dir)
    assert scene.name == "taskonomy_allensville"
    assert scene.meta["view_names"] == ["point_0_view_0", "point_1_view_2", "point_2_view_4"]
    # 1/512 m quantisation at up to ~4 m
    checks.matches_ground_truth(scene, gt, depth_rtol=2e-3, expected_valid=_expected_valid(gt))


def test_reprojection_consistent(converted, checks) -> None:
    checks.reprojection_consistent(read_scene(converted[1][0]))


def test_omnidata_layout(tmp_path, gt, checks) -> None:
    write_building(tmp_path / "raw", gt, omnidata=True, building="ihlen")
    (scene_dir,) = convert_dataset("taskonomy", tmp_path / "raw", tmp_path / "out")
    scene = read_scene(scene_dir)
    assert scene.name == "taskonomy_ihlen"
    checks.matches_ground_truth(scene, gt, depth_rtol=2e-3, expected_valid=_expected_valid(gt))


def test_bad_point_info_names_file(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[0], root)
    path = root / "allensville" / "point_info" / "point_1_view_2_domain_fixatedpose.json"
    doc = json.loads(path.read_text())
    del doc["field_of_view_rads"]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="point_1_view_2_domain_fixatedpose.json"):
        convert_dataset("taskonomy", root, tmp_path / "out")
    (root / "allensville" / "rgb" / "point_0_view_0_domain_rgb.png").unlink()
    with pytest.raises(FileNotFoundError, match="point_0_view_0_domain_rgb.png"):
        convert_dataset("taskonomy", root, tmp_path / "out")
