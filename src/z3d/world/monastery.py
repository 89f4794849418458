"""The pybullet samurai monastery: an optional out-of-domain outdoor scene.

``pybullet_data/samurai_monastry.obj`` (zlib licence, ~125 k triangles, Y-up, material colours)
comes with the ``pybullet`` wheel. It is found without importing pybullet; when it is absent
the generator simply makes no monastery scenes. Cameras walk at standing height above the
ground, found by casting rays down.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from z3d.world.attribution import AttributionRecord
from z3d.world.mesh import Material, TexturedMesh
from z3d.world.renderer import RenderScene
from z3d.world.trajectories import TrajectoryConfig, look_at

MONASTERY_FILE = "samurai_monastry.obj"
MONASTERY_RECORD = AttributionRecord(
    name="Samurai monastery",
    creator="pybullet_data (Bullet Physics)",
    licence="zlib",
    collection="pybullet_data",
    item_id="samurai_monastry.obj",
)
# The URDF turns the Y-up model z-up with a +90 degree rotation about x: (x, y, z) -> (x, -z, y).
_ZUP_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def monastery_path() -> Path | None:
    """Path of the monastery OBJ when the ``pybullet`` wheel's data is installed, else ``None``."""
    try:
        spec = importlib.util.find_spec("pybullet_data")
    except (ImportError, ValueError):
        return None
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / MONASTERY_FILE
    return path if path.is_file() else None


def load_monastery(path: Path) -> list[tuple[str, TexturedMesh]]:
    """The monastery's parts (one per OBJ material group) in the z-up world, in metres."""
    import trimesh

    scene = trimesh.load(path, force="scene")
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        material = getattr(geom.visual, "material", None)
        colour = getattr(material, "main_color", None)
        colour = np.full(3, 163.0) if colour is None else np.asarray(colour, dtype=np.float64)[:3]
        vertices = (
            trimesh.transform_points(np.asarray(geom.vertices, dtype=np.float64), transform) @ _ZUP_FROM_YUP.T
        )
        parts.append(
            (
                str(geom_name),
                TexturedMesh(
                    vertices=vertices,
                    faces=np.asarray(geom.faces),
                    uv=np.zeros((len(vertices), 2)),
                    face_material=np.zeros(len(geom.faces), np.int32),
                    materials=(Material(colour=colour / 255.0),),
                ),
            )
        )
    return parts


def _ground(scene: RenderScene, xy: np.ndarray, top: float) -> np.ndarray:
    """Height of the first surface below ``top`` at each ``xy`` (nan where there is none)."""
    origins = np.concatenate([xy, np.full((len(xy), 1), top)], axis=1)
    hit = scene.intersect(origins, np.tile([0.0, 0.0, -1.0], (len(xy), 1)))
    return np.where(np.isfinite(hit["t"]), top - hit["t"], np.nan)


def _clearance(scene: RenderScene, eye: np.ndarray, num_dirs: int = 8) -> float:
    """Distance to the nearest obstacle around ``eye`` (horizontal rays and one up)."""
    angles = np.arange(num_dirs) * 2 * np.pi / num_dirs
    dirs = np.concatenate([np.stack([np.cos(angles), np.sin(angles), np.zeros(num_dirs)], 1), [[0, 0, 1.0]]])
    hit = scene.intersect(np.tile(eye, (len(dirs), 1)), dirs)
    return float(hit["t"].min())


def monastery_trajectory(
    scene: RenderScene, rng: np.random.Generator, num_views: int, config: TrajectoryConfig
) -> tuple[np.ndarray, list[str]]:
    """A walk at standing height through the monastery, then far viewpoints.

    Returns:
        ``cam_from_world`` ``[N, 4, 4]`` and a label per view (``"walk"`` / ``"far"``).
    """
    lo, hi = scene.bounds()
    centre, half = (lo[:2] + hi[:2]) / 2, (hi[:2] - lo[:2]) / 2
    top = lo[2] + 1.5  # below the roofs: the ground of the courtyards and paths

    def standing_eye(xy: np.ndarray) -> np.ndarray | None:
        ground = _ground(scene, xy[None], top)[0]
        if not np.isfinite(ground) or ground > lo[2] + 1.2:
            return None
        eye = np.array([*xy, ground + rng.uniform(config.min_height_m, config.max_height_m)])
        return eye if _clearance(scene, eye) > 1.0 else None

    def random_eye() -> np.ndarray:
        for _ in range(config.attempts):
            eye = standing_eye(centre + rng.uniform(-0.6, 0.6, 2) * half)
            if eye is not None:
                return eye
        return np.array([*centre, top + 1.6])

    num_walk = int(round(num_views * config.orbit_fraction))
    poses, labels = [], []
    eye, heading = random_eye(), rng.uniform(0, 2 * np.pi)
    pitch = np.deg2rad(rng.uniform(-15, -3))
    for _ in range(num_walk):
        for _ in range(12):
            nxt = standing_eye(eye[:2] + 0.6 * np.array([np.cos(heading), np.sin(heading)]))
            if nxt is not None:
                eye = np.array([nxt[0], nxt[1], 0.7 * eye[2] + 0.3 * nxt[2]])
                break
            heading += rng.choice([-1, 1]) * np.pi / 4  # blocked: turn
        heading += rng.normal(0, 0.05)
        direction = np.array(
            [np.cos(heading) * np.cos(pitch), np.sin(heading) * np.cos(pitch), np.sin(pitch)]
        )
        poses.append(look_at(eye, eye + direction))
        labels.append("walk")
    for _ in range(num_views - num_walk):
        far = random_eye()
        yaw, tilt = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(-20, 0))
        poses.append(
            look_at(
                far, far + np.array([np.cos(yaw) * np.cos(tilt), np.sin(yaw) * np.cos(tilt), np.sin(tilt)])
            )
        )
        labels.append("far")
    return np.stack(poses), labels
