"""MegaDepth adapter on a fixture in the MegaDepth release layout (h5 depth, COLMAP text model)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

from z3d.data.adapters import convert_dataset
from z3d.data.scene import read_scene

h5py = pytest.importorskip("h5py")

H, W = 120, 160
RAW_SCALE = 2.0  # the SfM camera describes images twice the size of the dense ones
SFM_SCALE = 3.7  # arbitrary SfM units per metre


def quaternion_wxyz(R: np.ndarray) -> list[float]:
    """(w, x, y, z) of a rotation close to identity (the fixture's cam_from_world rotations)."""
    w = np.sqrt(1.0 + np.trace(R)) / 2
    return [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]


def write_megadepth(root, gt) -> None:
    dense = root / "MegaDepth_v1" / "0015" / "dense0"
    sparse = root / "MegaDepth_v1_SfM" / "0015" / "sparse" / "manhattan" / "0"
    for d in (dense / "imgs", dense / "depths", sparse):
        d.mkdir(parents=True)
    K = gt.K[0]
    # COLMAP: pixel centres at +0.5, SIMPLE_RADIAL (f, cx, cy, k) for the raw image size.
    f, cx, cy = (
        float(x) for x in (K[0, 0] * RAW_SCALE, (K[0, 2] + 0.5) * RAW_SCALE, (K[1, 2] + 0.5) * RAW_SCALE)
    )
    (sparse / "cameras.txt").write_text(
        f"# Camera list\n# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n1 SIMPLE_RADIAL {int(W * RAW_SCALE)} "
        f"{int(H * RAW_SCALE)} {f!r} {cx!r} {cy!r} 0.01\n"
    )
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
    ]
    names = [f"{1000 + i}_abc_o.jpg" for i in range(gt.K.shape[0])]
    for i, name in enumerate(names):
        q = quaternion_wxyz(gt.cam_from_world[i][:3, :3])
        t = gt.cam_from_world[i][:3, 3] * SFM_SCALE
        lines += [" ".join(str(float(x)) for x in [i + 1, *q, *t]) + f" 1 {name}", "12.5 30.1 -1"]
        Image.fromarray(gt.images[i]).save(dense / "imgs" / name, quality=95, subsampling=0)
        depth = (gt.depth[i] * SFM_SCALE).astype(np.float32)
        depth[50:60, 70:90] = 0.0  # MVS holes
        with h5py.File(dense / "depths" / f"{name[:-4]}.h5", "w") as fh:
            fh.create_dataset("depth", data=depth)
    # An image with only an ordinal mask, and one registered image without any depth: both skipped.
    for extra, with_depth in (("2000_ord_o.jpg", True), ("2001_nodepth_o.jpg", False)):
        lines += [f"9{len(lines)} 1 0 0 0 0 0 0 1 {extra}", ""]
        Image.fromarray(gt.images[0]).save(dense / "imgs" / extra)
        if with_depth:
            with h5py.File(dense / "depths" / f"{extra[:-4]}.h5", "w") as fh:
                fh.create_dataset("depth", data=np.ones((2, 2), np.float32))
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def gt(checks):
    return checks.make_ground_truth(checks.pinhole(120.0, 120.0, 79.5, 59.5), H, W)


@pytest.fixture(scope="module")
def converted(tmp_path_factory, gt):
    root = tmp_path_factory.mktemp("megadepth_raw")
    write_megadepth(root, gt)
    return root, convert_dataset("megadepth", root, tmp_path_factory.mktemp("megadepth_out"), split="train")


def test_sfm_scale_colmap_poses_and_scaled_K(converted, gt, checks) -> None:
    _, (scene_dir,) = converted
    scene = read_scene(scene_dir)
    assert scene.name == "megadepth_0015_dense0"
    assert scene.units == "relative" and not scene.is_metric
    assert scene.meta["view_names"] == ["1000_abc_o.jpg", "1001_abc_o.jpg", "1002_abc_o.jpg"]
    expected_valid = np.ones(gt.depth.shape, dtype=bool)
    expected_valid[:, 50:60, 70:90] = False
    checks.matches_ground_truth(
        scene,
        gt,
        depth_scale=SFM_SCALE,
        translation_scale=SFM_SCALE,
        image_mean_atol=3,
        expected_valid=expected_valid,
    )


def test_reprojection_consistent(converted, checks) -> None:
    checks.reprojection_consistent(read_scene(converted[1][0]))


def test_missing_sfm_model_skips_scene_with_warning(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[0], root)
    shutil.rmtree(root / "MegaDepth_v1_SfM")
    with pytest.warns(UserWarning, match="images.txt"):
        assert convert_dataset("megadepth", root, tmp_path / "out") == []


def test_bad_depth_names_file(converted, tmp_path) -> None:
    root = tmp_path / "raw"
    shutil.copytree(converted[0], root)
    path = root / "MegaDepth_v1" / "0015" / "dense0" / "depths" / "1001_abc_o.h5"
    with h5py.File(path, "w") as fh:
        fh.create_dataset("depth", data=np.ones((H, W + 1), np.float32))
    with pytest.raises(ValueError, match="1001_abc_o.h5"):
        convert_dataset("megadepth", root, tmp_path / "out")
