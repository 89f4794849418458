"""Cameras for the toy world: intrinsics, look-at poses and trajectories with high and low overlap.

A trajectory has two segments: a smooth *orbit* (the camera circles a free spot at standing
height, looking across the room, a few degrees per view: neighbours overlap strongly) and
*far* viewpoints (random free positions, each looking at a random piece of furniture: low
overlap with the rest). Poses are OpenCV ``cam_from_world`` in the z-up world.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from z3d.world.layout import Placement
from z3d.world.rooms import RoomShape

# cam_from_world [4, 4] -> fraction of the view that shows furniture (not walls, floor, ceiling)
ContentScore = Callable[[np.ndarray], float]


@dataclass(frozen=True, kw_only=True)
class TrajectoryConfig:
    """Camera sampling ranges.

    Attributes:
        fov_deg: horizontal field of view.
        min_height_m: lowest camera height.
        max_height_m: highest camera height.
        orbit_fraction: share of the views on the smooth orbit (the rest are far viewpoints).
        orbit_step_deg: range of the angular step between orbit views.
        pitch_deg: range of the downward tilt (negative looks down).
        wall_margin_m: minimum distance of a camera from walls.
        furniture_margin_m: minimum distance of a camera from furniture footprints.
        min_target_dist_m: far viewpoints look at furniture at least this far away.
        attempts: sampling attempts for each choice.
        min_content: wanted fraction of a view showing furniture (with a content scorer).
        scored_candidates: candidates scored per choice before taking the best.
    """

    fov_deg: float = 65.0
    min_height_m: float = 1.4
    max_height_m: float = 1.7
    orbit_fraction: float = 0.67
    orbit_step_deg: tuple[float, float] = (4.0, 9.0)
    pitch_deg: tuple[float, float] = (-28.0, -8.0)
    wall_margin_m: float = 0.35
    furniture_margin_m: float = 0.2
    min_target_dist_m: float = 1.2
    attempts: int = 200
    min_content: float = 0.2
    scored_candidates: int = 12

    def __post_init__(self) -> None:
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"TrajectoryConfig.fov_deg: expected in [10, 150], got {self.fov_deg}")
        if not 0.0 <= self.orbit_fraction <= 1.0:
            raise ValueError(
                f"TrajectoryConfig.orbit_fraction: expected in [0, 1], got {self.orbit_fraction}"
            )


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """Pinhole ``K`` with square pixels, horizontal FoV ``fov_deg`` and centre ``((W-1)/2, (H-1)/2)``.

    Shapes:
        -> [3, 3].
    """
    if width < 1 or height < 1:
        raise ValueError(f"intrinsics: image size must be positive, got {width}x{height}")
    f = (width / 2.0) / np.tan(np.deg2rad(fov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(
    eye: np.ndarray, target: np.ndarray, *, up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """OpenCV ``cam_from_world`` of a camera at ``eye`` looking at ``target`` (no roll).

    Shapes:
        eye [3], target [3] -> [4, 4].
    """
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    forward /= norm
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-6:
        raise ValueError("look_at: viewing direction is parallel to up")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    world_from_cam_R = np.stack([right, down, forward], axis=1)  # columns: camera axes in the world
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = world_from_cam_R.T
    cam_from_world[:3, 3] = -world_from_cam_R.T @ eye
    return cam_from_world


def _direction(yaw: float, pitch: float) -> np.ndarray:
    return np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])


class FreeSpace:
    """Where a standing camera may be: inside the room, away from walls and furniture footprints.

    Args:
        shape: the room footprint.
        placements: placed furniture (anything whose box starts below the cameras is an obstacle).
        config: margins.
    """

    def __init__(self, shape: RoomShape, placements: list[Placement], config: TrajectoryConfig) -> None:
        self.shape = shape
        self.config = config
        m = config.furniture_margin_m
        boxes = [p.box for p in placements if p.box[0, 2] < config.max_height_m + 0.3]
        self.obstacles = np.array(
            [[b[0, 0] - m, b[0, 1] - m, b[1, 0] + m, b[1, 1] + m] for b in boxes]
        ).reshape(-1, 4)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """``[N]`` bool for points ``[N, 2]``."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        free = self.shape.contains_points(xy, margin=self.config.wall_margin_m)
        if len(self.obstacles):
            o = self.obstacles
            inside = (
                (xy[:, None, 0] > o[None, :, 0])
                & (xy[:, None, 0] < o[None, :, 2])
                & (xy[:, None, 1] > o[None, :, 1])
                & (xy[:, None, 1] < o[None, :, 3])
            )
            free &= ~inside.any(axis=1)
        return free

    def sample(self, rng: np.random.Generator, num: int) -> np.ndarray:
        """Up to ``num`` free points ``[n, 2]`` drawn uniformly over the room."""
        pts = rng.uniform((0.0, 0.0), (self.shape.width, self.shape.depth), size=(num * 8, 2))
        return pts[self.is_free(pts)][:num]


def _orbit_poses(
    centre: np.ndarray, radius: float, theta: np.ndarray, rng: np.random.Generator, config: TrajectoryConfig
) -> list[np.ndarray]:
    """Poses along an orbit: looking across the orbit centre (or panning when ``radius`` is 0)."""
    offset = rng.uniform(-0.45, 0.45)  # look a little off the orbit centre
    height = rng.uniform(config.min_height_m, config.max_height_m)
    pitch0 = np.deg2rad(rng.uniform(*config.pitch_deg))
    poses = []
    for k, th in enumerate(theta):
        eye_xy = centre + radius * np.array([np.cos(th), np.sin(th)])
        yaw = th + np.pi + offset if radius > 0 else th
        pitch = pitch0 + np.deg2rad(3.0) * np.sin(0.7 * k)
        eye = np.array([*eye_xy, height + 0.04 * np.sin(0.5 * k)])
        poses.append(look_at(eye, eye + _direction(yaw, pitch)))
    return poses


def _orbit(
    free: FreeSpace,
    rng: np.random.Generator,
    num_views: int,
    config: TrajectoryConfig,
    content_score: ContentScore | None,
) -> list[np.ndarray]:
    """A smooth orbit whose cameras are all free; with a scorer, one that sees enough furniture."""
    x0, y0, x1, y1 = free.shape.rects[0]
    size = min(x1 - x0, y1 - y0)
    step = np.deg2rad(rng.uniform(*config.orbit_step_deg))
    angles_rel = step * np.arange(num_views)
    best, best_score, num_valid = None, -1.0, 0
    for attempt in range(config.attempts):
        shrink = 1.0 - attempt / config.attempts  # fall back to tighter orbits
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) + rng.normal(0, 0.15 * size, 2) * shrink
        radius = rng.uniform(0.15, 0.35) * size * shrink
        theta = rng.uniform(0, 2 * np.pi) + angles_rel * rng.choice([-1, 1])
        eyes = centre + radius * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        if not free.is_free(eyes).all():
            continue
        poses = _orbit_poses(centre, radius, theta, rng, config)
        if content_score is None:
            return poses
        score = float(np.mean([content_score(poses[k]) for k in {0, num_views // 2, num_views - 1}]))
        if score > best_score:
            best, best_score = poses, score
        num_valid += 1
        if best_score >= config.min_content or num_valid >= config.scored_candidates:
            break
    if best is not None:
        return best
    spot = free.sample(rng, 1)  # nowhere to orbit: stand still and pan
    centre = spot[0] if len(spot) else np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    return _orbit_poses(centre, 0.0, rng.uniform(0, 2 * np.pi) + angles_rel, rng, config)


def _far_candidate(
    free: FreeSpace, centres: list[np.ndarray], rng: np.random.Generator, config: TrajectoryConfig
) -> np.ndarray | None:
    """One free viewpoint looking at a random piece of furniture at least a little away."""
    eyes = free.sample(rng, 4)
    for eye_xy in eyes:
        eye = np.array([*eye_xy, rng.uniform(config.min_height_m, config.max_height_m)])
        for _ in range(8):
            if centres:
                target = centres[int(rng.integers(len(centres)))].copy()
                target[2] = np.clip(target[2], 0.3, 1.2)
            else:
                target = np.array([rng.uniform(0, free.shape.width), rng.uniform(0, free.shape.depth), 0.8])
            dist = np.linalg.norm(target[:2] - eye[:2])
            pitch = np.arctan2(target[2] - eye[2], max(dist, 1e-6))
            if dist >= config.min_target_dist_m and np.deg2rad(-50) < pitch < np.deg2rad(5):
                return look_at(eye, target + rng.normal(0, 0.1, 3))
    return None


def _far_views(
    free: FreeSpace,
    placements: list[Placement],
    rng: np.random.Generator,
    num_views: int,
    config: TrajectoryConfig,
    content_score: ContentScore | None,
) -> list[np.ndarray]:
    """Independent viewpoints, each looking at furniture (with a scorer: the best of a few)."""
    centres = [(p.box[0] + p.box[1]) / 2 for p in placements]
    poses = []
    for _ in range(num_views):
        best, best_score = None, -1.0
        for _ in range(config.scored_candidates if content_score is not None else 4):
            pose = _far_candidate(free, centres, rng, config)
            if pose is None:
                continue
            if content_score is None:
                best = pose
                break
            score = content_score(pose)
            if score > best_score:
                best, best_score = pose, score
            if best_score >= config.min_content:
                break
        if best is None:  # a crowded room: look across it from its middle
            eye = np.array([free.shape.width / 2, free.shape.depth / 2, config.min_height_m])
            best = look_at(eye, eye + _direction(rng.uniform(0, 2 * np.pi), np.deg2rad(-15)))
        poses.append(best)
    return poses


def room_trajectory(
    shape: RoomShape,
    placements: list[Placement],
    rng: np.random.Generator,
    num_views: int,
    config: TrajectoryConfig,
    *,
    content_score: ContentScore | None = None,
) -> tuple[np.ndarray, list[str]]:
    """Camera poses for a furnished room: an orbit segment then far viewpoints.

    Args:
        shape: the room footprint.
        placements: the furniture (obstacles and far-view targets).
        rng: random generator.
        num_views: number of cameras.
        config: sampling ranges.
        content_score: optional ``cam_from_world -> fraction of the view showing furniture``;
            candidates below ``config.min_content`` are replaced by better ones when possible.

    Returns:
        ``cam_from_world`` ``[N, 4, 4]`` (OpenCV) and a segment label per view (``"orbit"`` / ``"far"``).
    """
    if num_views < 1:
        raise ValueError(f"num_views: expected >= 1, got {num_views}")
    free = FreeSpace(shape, placements, config)
    num_orbit = int(round(num_views * config.orbit_fraction))
    poses = _orbit(free, rng, num_orbit, config, content_score) if num_orbit else []
    poses += _far_views(free, placements, rng, num_views - num_orbit, config, content_score)
    labels = ["orbit"] * num_orbit + ["far"] * (num_views - num_orbit)
    return np.stack(poses), labels
