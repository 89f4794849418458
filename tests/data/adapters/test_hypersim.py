"""Hypersim adapter on a fixture in Hypersim's release layout (HDF5 distance maps, OpenGL poses)."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.adapters.hypersim import tonemap
from z3d.data.scene import read_scene

h5py = pytest.importorskip("h5py")

H, W = 48, 64
METERS_PER_ASSET_UNIT = 0.0254
GL_FLIP3 = np.diag([1.0, -1.0, -1.0])
TILT_SHIFT = (0.05, -0.03)  # M_proj_02, M_proj_12 of the scene with a camera CSV row


def _h5(path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as fh:
        fh.create_dataset("dataset", data=data)


def distance_from_z(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Euclidean distance of each pixel's point: z * ||((u - cx)/fx, (v - cy)/fy, 1)||."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(x**2 + y**2 + 1)


def write_scene(root, name, gt, *, hdr: bool) -> None:
    """One camera trajectory ``cam_00`` with the ground-truth frames; frame 1 has invalid pixels."""
    scene = root / name
    (scene / "_detail").mkdir(parents=True)
    (scene / "_detail" / "metadata_scene.csv").write_text(
        f"parameter_name,parameter_value\nmeters_per_asset_unit,{METERS_PER_ASSET_UNIT}\n"
    )
    world_from_cam = np.linalg.inv(gt.cam_from_world)  # [N, 4, 4]
    _h5(
        scene / "_detail" / "cam_00" / "camera_keyframe_orientations.hdf5",
        world_from_cam[:, :3, :3] @ GL_FLIP3,
    )
    _h5(
        scene / "_detail" / "cam_00" / "camera_keyframe_positions.hdf5",
        world_from_cam[:, :3, 3] / METERS_PER_ASSET_UNIT,
    )
    geo = scene / "images" / "scene_cam_00_geometry_hdf5"
    for i in range(gt.K.shape[0]):
        distance = distance_from_z(gt.depth[i], gt.K[i]).astype(np.float32)
        entity = np.ones((H, W), dtype=np.int32)
        if i == 1:
            distance[:5, :7] = np.nan
            entity[-5:, -7:] = -1
        _h5(geo / f"frame.{i:04d}.depth_meters.hdf5", distance)
        _h5(geo / f"frame.{i:04d}.render_entity_id.hdf5", entity)
        if hdr:  # linear light whose tone mapping is proportional to the ground-truth RGB
            _h5(
                scene / "images" / "scene_cam_00_final_hdf5" / f"frame.{i:04d}.color.hdf5",
                (gt.images[i] / 255.0) ** 2.2 * 3.0,
            )
        else:
            preview = scene / "images" / "scene_cam_00_final_preview"
            preview.mkdir(parents=True, exist_ok=True)
            Image.fromarray(gt.images[i]).save(
                preview / f"frame.{i:04d}.tonemap.jpg", quality=95, subsampling=0
            )


def _expected_valid() -> np.ndarray:
    valid = np.ones((3, H, W), dtype=bool)
    valid[1, :5, :7] = False
    valid[1, -5:, -7:] = False
    return valid


@pytest.fixture(scope="module")
def converted(tmp_path_factory, checks):
    """ai_001_001: standard camera, preview JPEGs; ai_001_002: tilt-shift M_proj from the CSV, HDR."""
    f = (W / 2) / np.tan(np.pi / 6)
    gt_std = checks.make_ground_truth(checks.pinhole(f, f, (W - 1) / 2, (H - 1) / 2), H, W)
    p02, p12 = TILT_SHIFT
    K_tilt = checks.pinhole(f, f, (1 - p02) * W / 2 - 0.5, (1 + p12) * H / 2 - 0.5)
    gt_tilt = checks.make_ground_truth(K_tilt, H, W)
    root = tmp_path_factory.mktemp("hypersim_raw")
    write_scene(root, "ai_001_001", gt_std, hdr=False)
    write_scene(root, "ai_001_002", gt_tilt, hdr=True)
    write_scene(root, "ai_001_003", gt_std, hdr=False)  # in the test partition
    M_proj = np.array(
        [[f / (W / 2), 0, p02, 0], [0, f / (H / 2), p12, 0], [0, 0, -1.002, -2.002], [0, 0, -1, 0]]
    )
    with open(root / "metadata_camera_parameters.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            ["scene_name", "settings_units_info_meters_scale"]
            + [f"M_proj_{r}{c}" for r in range(4) for c in range(4)]
        )
        writer.writerow(["ai_001_002", METERS_PER_ASSET_UNIT, *M_proj.reshape(-1).tolist()])
    with open(root / "metadata_images_split_scene_v1.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            [
                "scene_name",
                "camera_name",
                "frame_id",
                "included_in_public_release",
                "exclude_reason",
                "split_partition_name",
            ]
        )
        for scene, part in (("ai_001_001", "train"), ("ai_001_002", "train"), ("ai_001_003", "test")):
            for i in range(3):
                writer.writerow([scene, "cam_00", i, True, "", part])
    dirs = convert_dataset("hypersim", root, tmp_path_factory.mktemp("hypersim_out"), split="train")
    return root, dirs, gt_std, gt_tilt


def test_split_csv_selects_scenes(converted) -> None:
    assert [d.name for d in converted[1]] == ["hypersim_ai_001_001", "hypersim_ai_001_002"]


def test_distance_to_z_and_opengl_poses(converted, checks) -> None:
    _, dirs, gt_std, gt_tilt = converted
    scene = read_scene(dirs[0])
    assert scene.meta["intrinsics"] == "standard 60 deg"
    checks.matches_ground_truth(
        scene, gt_std, depth_rtol=1e-5, image_mean_atol=3, expected_valid=_expected_valid()
    )
    tilt = read_scene(dirs[1])
    assert tilt.meta["intrinsics"] == "M_proj"
    np.testing.assert_allclose(tilt.K, gt_tilt.K, atol=1e-6)
    np.testing.assert_allclose(tilt.depth[tilt.valid], gt_tilt.depth[tilt.valid], rtol=1e-5)
    np.testing.assert_array_equal(tilt.valid, _expected_valid())


def test_hdr_tone_mapping_is_proportional(converted) -> None:
    _, dirs, _, gt_tilt = converted
    images = read_scene(dirs[1]).images.astype(np.float64)
    for out, src in zip(images, gt_tilt.images.astype(np.float64)):  # one exposure scale per view
        keep = (src > 20) & (out < 255)  # skip dark pixels (rounding) and clipped ones
        ratio = out[keep] / src[keep]
        assert keep.mean() > 0.5 and ratio.std() / ratio.mean() < 0.02


def test_tonemap_puts_90th_percentile_at_0_8() -> None:
    grey = np.random.default_rng(0).uniform(0.01, 5.0, size=(20, 30))
    out = tonemap(np.repeat(grey[..., None], 3, axis=-1), np.ones((20, 30), bool))
    assert abs(np.percentile(out[..., 0], 90) - 0.8 * 255) <= 1.5


def test_reprojection_consistent(converted, checks) -> None:
    for scene_dir in converted[1]:
        checks.reprojection_consistent(read_scene(scene_dir))


def test_missing_orientation_file_names_it(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[0], root)
    (root / "ai_001_001" / "_detail" / "cam_00" / "camera_keyframe_orientations.hdf5").unlink()
    with pytest.raises(FileNotFoundError, match="camera_keyframe_orientations.hdf5"):
        convert_dataset("hypersim", root, tmp_path / "out", split="train")
