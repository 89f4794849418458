"""Rooms, textures, furniture layout and camera trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from z3d.geometry.cameras import validate_cam_from_world
from z3d.world.layout import LayoutConfig, furnish, is_support
from z3d.world.primitives import ProceduralLibrary
from z3d.world.rooms import RoomConfig, RoomShape, build_room_shell, sample_room_shape
from z3d.world.textures import TEXTURES, make_texture, periodic_noise
from z3d.world.trajectories import FreeSpace, TrajectoryConfig, intrinsics, look_at, room_trajectory


def _shoelace(poly: np.ndarray) -> float:
    return 0.5 * float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))


@pytest.mark.parametrize("seed", range(6))
def test_room_shapes(seed: int) -> None:
    config = RoomConfig(l_shape_prob=0.5)
    shape = sample_room_shape(np.random.default_rng(seed), config)
    assert (
        config.min_size_m
        <= min(shape.width, shape.depth)
        <= max(shape.width, shape.depth)
        <= config.max_size_m
    )
    poly = shape.polygon
    assert len(poly) == (6 if shape.kind == "l_shape" else 4)
    assert _shoelace(poly) == pytest.approx(shape.area)  # counter-clockwise, and rects tile the floor
    for wall in shape.walls():
        mid = (wall.start + wall.end) / 2
        assert shape.contains_points(mid + 0.01 * wall.inward)[0]
        assert not shape.contains_points(mid - 0.01 * wall.inward)[0]


def test_l_shape_excludes_notch() -> None:
    shape = RoomShape(kind="l_shape", width=6, depth=5, height=2.6, notch=(4, 3, 6, 5))
    assert shape.contains_points(np.array([[1.0, 1.0], [5.0, 1.0], [1.0, 4.0]])).all()
    assert not shape.contains_points(np.array([[5.0, 4.0]]))[0]
    assert shape.contains_rect((0.5, 0.5, 3.5, 2.5)) and not shape.contains_rect((3.5, 2.5, 4.5, 3.5))
    shell = build_room_shell(shape, np.random.default_rng(0), RoomConfig(texture_size=32))
    names = [name for name, _ in shell.parts]
    assert names[:2] == ["floor", "ceiling"] and len(names) == 2 + 6
    assert len(shell.point_lights) == 2


@pytest.mark.parametrize("kind", sorted(TEXTURES))
def test_textures_are_seeded_and_tile(kind: str) -> None:
    a = make_texture(kind, np.random.default_rng(5), size=64)
    b = make_texture(kind, np.random.default_rng(5), size=64)
    c = make_texture(kind, np.random.default_rng(6), size=64)
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.std() > 1.0  # not a flat colour


def test_periodic_noise_wraps_seamlessly() -> None:
    n = periodic_noise(np.random.default_rng(0), 128, scale=6.0)
    step = np.abs(np.diff(n, axis=1)).mean()
    seam = np.abs(n[:, 0] - n[:, -1]).mean()
    assert seam < 2.0 * step


def _boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all(a[0] < b[1] - 1e-9) and np.all(b[0] < a[1] - 1e-9))


@pytest.mark.parametrize("seed", range(4))
def test_layout_no_overlap_inside_room_small_on_supports(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = sample_room_shape(rng, RoomConfig())
    theme, placed = furnish(shape, ProceduralLibrary().items, rng, LayoutConfig())
    assert len(placed) >= 3
    for k, p in enumerate(placed):
        assert shape.contains_rect((p.box[0, 0], p.box[0, 1], p.box[1, 0], p.box[1, 1]))
        for j in range(k):
            if p.support_idx == j:
                continue
            # Chairs at a table may tuck under it; otherwise nothing intersects.
            tucked = placed[j].item.name.lower().endswith("table") and "chair" in p.item.name.lower()
            assert tucked or not _boxes_overlap(p.box, placed[j].box), (p.item.name, placed[j].item.name)
        if p.role == "small":
            support = placed[p.support_idx]
            assert is_support(support.item)
            assert p.box[0, 2] == pytest.approx(support.box[0, 2] + support.item.support_height)
            assert np.all(p.box[0, :2] >= support.box[0, :2]) and np.all(p.box[1, :2] <= support.box[1, :2])
        # The transform puts the asset's footprint centre at the box centre.
        np.testing.assert_allclose(p.world_from_asset[:2, 3], (p.box[0, :2] + p.box[1, :2]) / 2, atol=1e-9)


def test_intrinsics_and_look_at() -> None:
    K = intrinsics(112, 80, 60.0)
    assert K[0, 2] == pytest.approx(55.5) and K[1, 2] == pytest.approx(39.5)
    assert 2 * np.degrees(np.arctan(56 / K[0, 0])) == pytest.approx(60.0)
    eye, target = np.array([1.0, 2.0, 1.5]), np.array([4.0, 6.0, 0.5])
    T = look_at(eye, target)
    validate_cam_from_world(T)
    p = T[:3, :3] @ target + T[:3, 3]
    assert p[0] == pytest.approx(0, abs=1e-9) and p[1] == pytest.approx(0, abs=1e-9) and p[2] > 0
    below = T[:3, :3] @ (eye + np.array([0, 0, -1.0]) + 0.1 * (target - eye)) + T[:3, 3]
    assert below[1] > 0  # OpenCV: y points down, so a point below the eye has positive y
    with pytest.raises(ValueError, match="coincide"):
        look_at(eye, eye)


def test_trajectory_cameras_free_and_overlapping() -> None:
    rng = np.random.default_rng(2)
    shape = sample_room_shape(rng, RoomConfig())
    _, placed = furnish(shape, ProceduralLibrary().items, rng, LayoutConfig())
    config = TrajectoryConfig()
    poses, labels = room_trajectory(shape, placed, rng, 12, config)
    assert poses.shape == (12, 4, 4) and labels.count("orbit") == 8 and labels.count("far") == 4
    validate_cam_from_world(poses)
    centres = np.stack([-T[:3, :3].T @ T[:3, 3] for T in poses])
    assert np.all(
        (centres[:, 2] >= config.min_height_m - 0.05) & (centres[:, 2] <= config.max_height_m + 0.05)
    )
    assert FreeSpace(shape, placed, config).is_free(centres[:, :2]).all()
    forward = poses[:, 2, :3]  # camera z axis in the world
    orbit_turn = np.degrees(np.arccos(np.clip((forward[:7] * forward[1:8]).sum(1), -1, 1)))
    assert orbit_turn.max() < 15.0, "orbit neighbours must be close (high overlap)"
    with pytest.raises(ValueError, match="num_views"):
        room_trajectory(shape, placed, rng, 0, config)
