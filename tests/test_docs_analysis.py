"""The analysis scripts behind docs/models.md tables (docs/analysis/): they import and parse their arguments."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ANALYSIS = Path(__file__).resolve().parents[1] / "docs" / "analysis"
SCRIPTS = sorted(ANALYSIS.glob("*.py"))


def test_there_are_analysis_scripts() -> None:
    assert {p.name for p in SCRIPTS} >= {
        "fit_subset.py",
        "layout_fill.py",
        "seen_pixels.py",
        "seen_tolerance.py",
        "unseen_surfaces.py",
    }


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_analysis_script_help(script: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "--data" in result.stdout


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_analysis_script_needs_its_data(script: Path) -> None:
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "--data" in result.stderr


def _load(name: str):
    """A docs/analysis script as a module (its functions, without running ``main``)."""
    spec = importlib.util.spec_from_file_location(f"z3d_analysis_{name}", ANALYSIS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_layout_fill_recovers_a_box_room() -> None:
    """The box fitted to a box room's points, ray-cast into a view, is that room's depth."""
    from z3d.data.overlap import box_room_depth, box_room_intrinsics, random_walk_cameras
    from z3d.geometry.projection import unproject_depth

    layout = _load("layout_fill")
    H = W = 24
    cam_from_world = random_walk_cameras(12, rng=np.random.default_rng(1))  # [12, 4, 4]
    K = box_room_intrinsics(12, H, W)  # [12, 3, 3]
    depth = box_room_depth(K, cam_from_world, H, W, pillar=None)  # [12, H, W]
    points = unproject_depth(
        torch.from_numpy(depth[:11]).double(),
        torch.from_numpy(K[:11]),
        world_from_cam=torch.linalg.inv(torch.from_numpy(cam_from_world[:11])),
    ).reshape(-1, 3)
    planes = layout.fit_box(points.numpy())
    assert planes[0] == pytest.approx((2, 0.0, +1), abs=1e-6)  # the floor
    assert (2, pytest.approx(3.0, abs=1e-6), -1) in planes  # the ceiling
    box, plane = layout.render_box(planes, K[11], cam_from_world[11], H, W)
    closed = np.isfinite(box)
    assert closed.mean() > 0.8 and (plane[closed] >= 0).all()
    np.testing.assert_allclose(box[closed], depth[11][closed], rtol=1e-6)
    # Without the floor plane the rays that leave through it stay open.
    open_box, _ = layout.render_box(planes[1:], K[11], cam_from_world[11], H, W)
    assert np.isinf(open_box[plane == 0]).all()


def test_unseen_surfaces_names_the_room_shell(tmp_path: Path) -> None:
    from z3d.data.scene import write_scene
    from z3d.world.generate import WorldConfig, generate_scene

    surfaces = _load("unseen_surfaces")
    scene = generate_scene(
        WorldConfig(split="test", num_views=2, width=16, height=16, furniture_root=None), 0
    )
    kinds = surfaces.instance_kinds(Path(write_scene(scene, tmp_path)))
    assert set(kinds.values()) == set(surfaces.KINDS)
    assert sorted(k for k, v in kinds.items() if v in ("floor", "ceiling")) == sorted(
        int(x["id"]) for x in scene.meta["instances"] if x["name"] in ("floor", "ceiling")
    )
    assert set(np.unique(scene.instance)) <= set(kinds)
