"""HM3D adapter on fixtures in the DUSt3R Habitat-render layout (EXR / npy depth, two camera forms)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.scene import read_scene

H, W = 48, 64
HFOV_DEG = 90.0
GL_FLIP3 = np.diag([1.0, -1.0, -1.0])


def quaternion_wxyz(R: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix, from its largest diagonal term (stable at 180 deg)."""
    t = np.trace(R)
    i = int(np.argmax([t, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        w = np.sqrt(1 + t) / 2
        q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    else:
        a, b, c = (i - 1, i % 3, (i + 1) % 3)  # axis a and the other two, cyclic
        v = np.sqrt(1 + R[a, a] - R[b, b] - R[c, c]) / 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[c, b] - R[b, c]) / (4 * v)
        q[1 + a], q[1 + b], q[1 + c] = v, (R[b, a] + R[a, b]) / (4 * v), (R[c, a] + R[a, c]) / (4 * v)
    return [float(x) for x in q]


def write_habitat_scene(scene_dir, gt, *, sensor_state: bool, exr: bool) -> None:
    scene_dir.mkdir(parents=True)
    for i in range(gt.K.shape[0]):
        key = f"00000007_{i + 1}"
        world_from_cam = np.linalg.inv(gt.cam_from_world[i])
        if sensor_state:
            # Habitat's sensor rotation is camera-to-world with OpenGL camera axes.
            params = {
                "hfov": HFOV_DEG,
                "position": world_from_cam[:3, 3].tolist(),
                "rotation": quaternion_wxyz(world_from_cam[:3, :3] @ GL_FLIP3),
            }
        else:
            params = {
                "camera_intrinsics": gt.K[i].tolist(),
                "R_cam2world": world_from_cam[:3, :3].tolist(),
                "t_cam2world": world_from_cam[:3, 3].tolist(),
            }
        (scene_dir / f"{key}_camera_params.json").write_text(json.dumps(params))
        Image.fromarray(gt.images[i]).save(scene_dir / f"{key}.png")
        depth = gt.depth[i].astype(np.float32)
        depth[:4, :4] = 0.0  # no hit
        depth[-4:, -4:] = np.nan
        if exr:
            import OpenEXR

            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            OpenEXR.File(header, {"Y": depth.astype(np.float16)}).write(str(scene_dir / f"{key}_depth.exr"))
        else:
            np.save(scene_dir / f"{key}_depth.npy", depth)


def _expected_valid(gt) -> np.ndarray:
    valid = np.ones(gt.depth.shape, dtype=bool)
    valid[:, :4, :4] = False
    valid[:, -4:, -4:] = False
    return valid


@pytest.fixture(scope="module")
def gt(checks):
    f = (W / 2) / np.tan(np.deg2rad(HFOV_DEG) / 2)
    return checks.make_ground_truth(checks.pinhole(f, f, (W - 1) / 2, (H - 1) / 2), H, W)


@pytest.fixture(scope="module")
def converted_state(tmp_path_factory, gt):
    root = tmp_path_factory.mktemp("hm3d_raw")
    write_habitat_scene(root / "hm3d" / "00800-TEEsavR23oF", gt, sensor_state=True, exr=False)
    return root, convert_dataset("hm3d", root, tmp_path_factory.mktemp("hm3d_out"), split="train")


def test_sensor_state_opengl_poses(converted_state, gt, checks) -> None:
    _, (scene_dir,) = converted_state
    scene = read_scene(scene_dir)
    assert scene.name == "hm3d_hm3d_00800-TEEsavR23oF"
    checks.matches_ground_truth(scene, gt, depth_rtol=1e-6, expected_valid=_expected_valid(gt))
    checks.reprojection_consistent(scene)


def test_dust3r_camera_json_with_exr_depth(tmp_path, gt, checks) -> None:
    pytest.importorskip("OpenEXR")
    write_habitat_scene(tmp_path / "raw" / "scene_a", gt, sensor_state=False, exr=True)
    (scene_dir,) = convert_dataset("hm3d", tmp_path / "raw", tmp_path / "out", max_views=2)
    scene = read_scene(scene_dir)
    sub = type(gt)(
        K=gt.K[[0, 2]],
        cam_from_world=gt.cam_from_world[[0, 2]],
        depth=gt.depth[[0, 2]],
        images=gt.images[[0, 2]],
    )
    checks.matches_ground_truth(
        scene, sub, depth_rtol=1e-3, expected_valid=_expected_valid(sub)
    )  # half floats
    checks.reprojection_consistent(scene)


def test_missing_depth_and_bad_camera_name_files(converted_state, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted_state[0], root)
    scene = root / "hm3d" / "00800-TEEsavR23oF"
    (scene / "00000007_2_camera_params.json").write_text(json.dumps({"hfov": 90.0}))
    with pytest.raises(ValueError, match="00000007_2_camera_params.json"):
        convert_dataset("hm3d", root, tmp_path / "out")
    (scene / "00000007_1_depth.npy").unlink()
    with pytest.raises(FileNotFoundError, match="00000007_1_depth"):
        convert_dataset("hm3d", root, tmp_path / "out")
