"""DTU adapter on a fixture in the MVSNet test-set layout plus Spann3R depth/masks (millimetres)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.scene import read_scene

H, W = 60, 80
MASK_ROWS, MASK_COLS = (10, 50), (15, 70)  # object mask rectangle in every view


def write_cam(path, cam_from_world_mm: np.ndarray, K: np.ndarray) -> None:
    lines = ["extrinsic"]
    lines += [" ".join(f"{x:.9f}" for x in row) for row in cam_from_world_mm]
    lines += ["", "intrinsic"]
    lines += [" ".join(f"{x:.9f}" for x in row) for row in K]
    lines += ["", "425.0 2.5"]
    path.write_text("\n".join(lines) + "\n")


def write_scan(scan_dir, gt, *, masks: bool = True) -> None:
    for sub in ("images", "cams", "depths", "binary_masks"):
        (scan_dir / sub).mkdir(parents=True)
    for i in range(gt.K.shape[0]):
        stem = f"{i:08d}"
        pose_mm = gt.cam_from_world[i].copy()
        pose_mm[:3, 3] *= 1000.0
        write_cam(scan_dir / "cams" / f"{stem}_cam.txt", pose_mm, gt.K[i])
        Image.fromarray(gt.images[i]).save(scan_dir / "images" / f"{stem}.jpg", quality=95, subsampling=0)
        depth_mm = (gt.depth[i] * 1000.0).astype(np.float32)
        depth_mm[0, 0] = np.nan
        np.save(scan_dir / "depths" / f"{stem}.npy", depth_mm)
        if masks:
            mask = np.zeros((H, W), dtype=np.uint8)
            mask[MASK_ROWS[0] : MASK_ROWS[1], MASK_COLS[0] : MASK_COLS[1]] = 255
            Image.fromarray(mask).save(scan_dir / "binary_masks" / f"{stem}.png")


@pytest.fixture(scope="module")
def gt(checks):
    return checks.make_ground_truth(checks.pinhole(70.0, 71.0, 40.2, 29.1), H, W)


@pytest.fixture(scope="module")
def converted(tmp_path_factory, gt):
    root = tmp_path_factory.mktemp("dtu_raw")
    write_scan(root / "scan24", gt)
    return root, convert_dataset("dtu", root, tmp_path_factory.mktemp("dtu_out"), split="ood")


def test_millimetres_and_eroded_mask(converted, gt, checks) -> None:
    _, (scene_dir,) = converted
    scene = read_scene(scene_dir)
    assert scene.name == "dtu_scan24" and scene.units == "mm" and scene.is_metric
    rows, cols = np.nonzero(scene.valid[0])
    # A 10x10 erosion removes 9-10 px across each dimension of the 40x55 rectangle, inside it.
    assert rows.min() >= MASK_ROWS[0] + 4 and rows.max() <= MASK_ROWS[1] - 5
    assert cols.min() >= MASK_COLS[0] + 4 and cols.max() <= MASK_COLS[1] - 5
    assert (
        (MASK_ROWS[1] - MASK_ROWS[0] - 10) <= rows.max() - rows.min() + 1 <= (MASK_ROWS[1] - MASK_ROWS[0] - 9)
    )
    assert (scene.valid == scene.valid[0]).all()
    np.testing.assert_allclose(scene.depth[scene.valid], gt.depth[scene.valid] * 1000.0, rtol=1e-6)
    np.testing.assert_allclose(scene.K, gt.K, atol=1e-6)
    np.testing.assert_allclose(
        scene.cam_from_world[:, :3, 3], gt.cam_from_world[:, :3, 3] * 1000.0, atol=1e-4
    )


def test_without_masks_matches_ground_truth(tmp_path, gt, checks) -> None:
    write_scan(tmp_path / "raw" / "scan1", gt, masks=False)
    (scene_dir,) = convert_dataset("dtu", tmp_path / "raw", tmp_path / "out")
    scene = read_scene(scene_dir)
    expected_valid = np.ones(gt.depth.shape, dtype=bool)
    expected_valid[:, 0, 0] = False  # NaN in the rendered depth
    checks.matches_ground_truth(
        scene,
        gt,
        depth_scale=1000.0,
        translation_scale=1000.0,
        image_mean_atol=3,
        expected_valid=expected_valid,
    )
    checks.reprojection_consistent(scene)


def test_reprojection_consistent_masked(converted, checks) -> None:
    checks.reprojection_consistent(read_scene(converted[1][0]), min_covisible=0.2)


def test_broken_cam_file_names_file(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[0], root)
    cam = root / "scan24" / "cams" / "00000001_cam.txt"
    good = cam.read_text()
    cam.write_text(good.replace("intrinsic", "intrinsics"))
    with pytest.raises(ValueError, match="00000001_cam.txt"):
        convert_dataset("dtu", root, tmp_path / "out")
    cam.write_text(good)
    (root / "scan24" / "depths" / "00000002.npy").unlink()
    with pytest.raises(FileNotFoundError, match="00000002.npy"):
        convert_dataset("dtu", root, tmp_path / "out")


def test_existing_scenes_are_never_replaced_unasked(converted, tmp_path) -> None:
    """Issue #13 case 3: `z3d data convert` into a root holding the scene refuses (--overwrite)."""
    import hashlib

    from typer.testing import CliRunner

    from z3d.cli.main import app

    root, (scene_dir,) = converted
    out = scene_dir.parent.parent
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.rglob("*")) if p.is_file()}
    result = CliRunner().invoke(
        app, ["data", "convert", "dtu", "--src", str(root), "--out", str(out), "--split", "ood"]
    )
    assert result.exit_code == 2 and "--out" in result.stderr and scene_dir.name in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    after = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.rglob("*")) if p.is_file()}
    assert after == before
    (again,) = convert_dataset("dtu", root, out, split="ood", overwrite=True)
    assert again == scene_dir
