"""Tests for z3d.eval.export: colour / 16-bit depth PNGs, PLY files and per-record exports."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from z3d.eval.export import (
    colorize_depth,
    depth_range,
    export_record,
    load_depth_png16,
    method_slug,
    save_depth_png,
    save_depth_png16,
    write_ply,
)


def test_smoke(tmp_path):
    depth = np.linspace(1.0, 3.0, 12, dtype=np.float32).reshape(3, 4)
    out = save_depth_png(depth, tmp_path / "d.png")
    with Image.open(out) as image:
        assert (image.mode, image.size) == ("RGB", (4, 3))


def test_colorize_invalid_black_and_range():
    depth = np.array([[1.0, 2.0], [np.nan, 0.0]])
    valid = np.array([[True, False], [True, True]])
    rgb = colorize_depth(depth, vmin=1.0, vmax=2.0, valid=valid, cmap="gray")
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 0] == 0).all()  # vmin of a grey ramp is black too
    assert (rgb[0, 1] == 0).all() and (rgb[1] == 0).all()  # masked, NaN and 0 are black
    assert (colorize_depth(np.array([[2.0, 5.0]]), vmin=1.0, vmax=2.0, cmap="gray") == 255).all()  # clipped
    assert depth_range(np.full((2, 2), 4.0)) == (2.0, 6.0)  # a flat map is widened
    assert depth_range(np.zeros((2, 2))) == (0.0, 1.0)  # no valid pixel


def test_png16_roundtrip_millimetres(tmp_path):
    depth = np.array([[1.2346, 0.0, 2.0], [np.nan, 70.0, 0.0001]], dtype=np.float32)
    valid = np.array([[True, True, False], [True, True, True]])
    out = save_depth_png16(depth, tmp_path / "d16.png", valid=valid)
    with Image.open(out) as image:
        stored = np.asarray(image)
    np.testing.assert_array_equal(stored, [[1235, 0, 0], [0, 65535, 1]])  # mm; 0 invalid; clipped
    back = load_depth_png16(out)
    np.testing.assert_allclose(back, [[1.235, 0.0, 0.0], [0.0, 65.535, 0.001]], atol=1e-6)
    coarse = save_depth_png16(depth, tmp_path / "s.png", scale=10.0)  # decimetres, all valid
    np.testing.assert_allclose(load_depth_png16(coarse, scale=10.0), [[1.2, 0, 2], [0, 70, 0.1]], atol=1e-6)


@pytest.mark.parametrize("binary", [True, False])
def test_write_ply_roundtrip(binary, tmp_path):
    rng = np.random.default_rng(0)
    points = rng.standard_normal((50, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    cloud = trimesh.load(write_ply(tmp_path / "c.ply", points, colors, binary=binary))
    assert isinstance(cloud, trimesh.PointCloud)
    np.testing.assert_allclose(cloud.vertices, points, atol=1e-6)
    np.testing.assert_array_equal(cloud.colors[:, :3], colors)
    bare = trimesh.load(write_ply(tmp_path / "bare.ply", points))
    np.testing.assert_allclose(bare.vertices, points, atol=1e-6)


def test_slugs():
    assert method_slug("LVSM+3DFM") == "lvsm-3dfm"
    assert method_slug("3DFM oracle") == "3dfm-oracle"
    assert method_slug("Z3D") == "z3d"


def test_export_record_names(records, tmp_path):
    written = export_record(records[0], tmp_path / "exp")
    names = [p.name for p in written]
    assert names == [
        *(f"scene-a_t{k}_{m}.png" for k in range(2) for m in ("gt", "z3d", "dd")),
        "scene-a_gt.ply",
        "scene-a_z3d.ply",
        "scene-a_dd.ply",
    ]
    assert sorted(p.name for p in (tmp_path / "exp").iterdir()) == sorted(names)  # no temp files
    gt = trimesh.load(tmp_path / "exp" / "scene-a_gt.ply")
    assert len(gt.vertices) == int(records[0].gt_valid.sum())
    # Target 0 has the identity pose: its first valid pixel (row 0, column 3) unprojects to
    # depth * K^-1 [u, v, 1] with u = 3, v = 0.
    d = records[0].gt_depth[0, 0, 3]
    np.testing.assert_allclose(gt.vertices[0], [d * (3 - 13.5) / 30, d * (0 - 13.5) / 30, d], rtol=1e-5)
    only = export_record(records[0], tmp_path / "one", methods=["DD"])
    assert [p.name for p in only][-1] == "scene-a_dd.ply" and len(only) == 2 * 2 + 2


def test_raises(records, tmp_path):
    with pytest.raises(ValueError, match="LVSM"):
        export_record(records[0], tmp_path, methods=["LVSM"])
    with pytest.raises(ValueError, match="points"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="colors"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 3)), np.zeros((4, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="depth"):
        save_depth_png16(np.zeros((2, 2, 2)), tmp_path / "x.png")
    with pytest.raises(ValueError, match="alphanumeric"):
        method_slug("+++")
    assert not list(tmp_path.iterdir())
