"""Room shells: box and L-shaped rooms (3-8 m) with textured floor, walls and ceiling.

The world is z-up, metres, with the room's bounding box at ``[0, W] x [0, D] x [0, height]``.
An L-shaped room is its bounding box minus one corner rectangle (the *notch*). Walls are
single-sided quads (the renderer sees both sides, but nothing lies behind them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from z3d.world.mesh import Material, TexturedMesh, concatenate, quad_mesh
from z3d.world.textures import CEILING_KINDS, FLOOR_KINDS, TEXTURE_SCALE_M, WALL_KINDS, make_texture

RoomKind = Literal["box", "l_shape"]
Rect = tuple[float, float, float, float]  # (x0, y0, x1, y1), x0 < x1, y0 < y1


@dataclass(frozen=True, kw_only=True)
class RoomConfig:
    """Ranges the room generator samples from.

    Attributes:
        min_size_m: smallest side of the bounding box.
        max_size_m: largest side of the bounding box.
        min_height_m: lowest ceiling.
        max_height_m: highest ceiling.
        l_shape_prob: probability of an L-shaped room.
        min_arm_m: narrowest arm of an L-shaped room.
        texture_size: side of the generated textures in pixels.
    """

    min_size_m: float = 3.0
    max_size_m: float = 8.0
    min_height_m: float = 2.5
    max_height_m: float = 3.0
    l_shape_prob: float = 0.4
    min_arm_m: float = 2.2
    texture_size: int = 256

    def __post_init__(self) -> None:
        if not 0 < self.min_size_m <= self.max_size_m:
            raise ValueError(
                f"RoomConfig: need 0 < min_size_m <= max_size_m, got {self.min_size_m}, {self.max_size_m}"
            )
        if not 0 < self.min_height_m <= self.max_height_m:
            raise ValueError("RoomConfig: need 0 < min_height_m <= max_height_m")


@dataclass(frozen=True, kw_only=True)
class Wall:
    """One wall segment, from ``start`` to ``end`` (counter-clockwise around the room).

    Attributes:
        start: ``[2]`` xy of the first end.
        end: ``[2]`` xy of the second end.
        inward: ``[2]`` unit normal pointing into the room.
    """

    start: np.ndarray
    end: np.ndarray
    inward: np.ndarray

    @property
    def length(self) -> float:
        """Wall length in metres."""
        return float(np.linalg.norm(self.end - self.start))


@dataclass(frozen=True, kw_only=True)
class RoomShape:
    """The footprint of a room: its bounding box minus an optional notch.

    Attributes:
        kind: ``"box"`` or ``"l_shape"``.
        width: bounding-box size along x.
        depth: bounding-box size along y.
        height: ceiling height.
        notch: the removed corner rectangle (L-shaped rooms), else ``None``.
    """

    kind: RoomKind
    width: float
    depth: float
    height: float
    notch: Rect | None = None

    @property
    def polygon(self) -> np.ndarray:
        """``[N, 2]`` footprint corners, counter-clockwise."""
        W, D = self.width, self.depth
        if self.notch is None:
            return np.array([[0, 0], [W, 0], [W, D], [0, D]], dtype=np.float64)
        x0, y0, x1, y1 = self.notch
        # Walk the bounding box CCW and replace the notched corner by the notch's inner corners.
        corners = [(0.0, 0.0), (W, 0.0), (W, D), (0.0, D)]
        out: list[tuple[float, float]] = []
        for cx, cy in corners:
            inside = x0 - 1e-9 <= cx <= x1 + 1e-9 and y0 - 1e-9 <= cy <= y1 + 1e-9
            if not inside:
                out.append((cx, cy))
                continue
            ix = x0 if np.isclose(cx, x1) else x1  # inner x of the notch
            iy = y0 if np.isclose(cy, y1) else y1
            prev = out[-1] if out else corners[-1]
            if np.isclose(prev[1], cy):  # arriving along a horizontal edge
                out += [(ix, cy), (ix, iy), (cx, iy)]
            else:
                out += [(cx, iy), (ix, iy), (ix, cy)]
        return np.asarray(out, dtype=np.float64)

    @property
    def rects(self) -> tuple[Rect, ...]:
        """Disjoint rectangles whose union is the floor (largest first)."""
        W, D = self.width, self.depth
        if self.notch is None:
            return ((0.0, 0.0, W, D),)
        x0, y0, x1, y1 = self.notch
        ny0, ny1 = (0.0, y1) if y0 <= 1e-9 else (y0, D)  # rows the notch occupies
        full = (0.0, ny1, W, D) if ny0 <= 1e-9 else (0.0, 0.0, W, ny0)
        part = (0.0 if x0 > 1e-9 else x1, ny0, x0 if x0 > 1e-9 else W, ny1)
        return tuple(sorted((full, part), key=lambda r: -(r[2] - r[0]) * (r[3] - r[1])))

    @property
    def area(self) -> float:
        """Floor area in m^2."""
        return float(sum((r[2] - r[0]) * (r[3] - r[1]) for r in self.rects))

    def walls(self) -> list[Wall]:
        """The wall segments, counter-clockwise, each with its inward normal."""
        poly = self.polygon
        walls = []
        for k in range(len(poly)):
            start, end = poly[k], poly[(k + 1) % len(poly)]
            direction = (end - start) / np.linalg.norm(end - start)
            walls.append(Wall(start=start, end=end, inward=np.array([-direction[1], direction[0]])))
        return walls

    def contains_points(self, xy: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """``[N]`` bool: points at least ``margin`` inside the room.

        Shapes:
            xy [N, 2] -> [N].
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        inside = (
            (xy[:, 0] >= margin)
            & (xy[:, 0] <= self.width - margin)
            & (xy[:, 1] >= margin)
            & (xy[:, 1] <= self.depth - margin)
        )
        if self.notch is not None:
            x0, y0, x1, y1 = self.notch
            in_notch = (
                (xy[:, 0] > x0 - margin)
                & (xy[:, 0] < x1 + margin)
                & (xy[:, 1] > y0 - margin)
                & (xy[:, 1] < y1 + margin)
            )
            inside &= ~in_notch
        return inside

    def contains_rect(self, rect: Rect, *, margin: float = 0.0) -> bool:
        """Whether an axis-aligned rectangle lies at least ``margin`` inside the room."""
        x0, y0, x1, y1 = rect
        if x0 < margin or y0 < margin or x1 > self.width - margin or y1 > self.depth - margin:
            return False
        if self.notch is None:
            return True
        nx0, ny0, nx1, ny1 = self.notch
        return not (x0 < nx1 + margin and x1 > nx0 - margin and y0 < ny1 + margin and y1 > ny0 - margin)


def sample_room_shape(rng: np.random.Generator, config: RoomConfig) -> RoomShape:
    """Draw a box or L-shaped room footprint and a ceiling height."""
    height = float(rng.uniform(config.min_height_m, config.max_height_m))
    W, D = (float(s) for s in rng.uniform(config.min_size_m, config.max_size_m, size=2))
    can_notch = min(W, D) >= 2 * config.min_arm_m
    if not can_notch or rng.random() >= config.l_shape_prob:
        return RoomShape(kind="box", width=W, depth=D, height=height)
    nw = float(rng.uniform(0.3, 0.55) * W)
    nd = float(rng.uniform(0.3, 0.55) * D)
    nw = min(nw, W - config.min_arm_m)
    nd = min(nd, D - config.min_arm_m)
    at_right, at_top = bool(rng.integers(2)), bool(rng.integers(2))
    x0, x1 = (W - nw, W) if at_right else (0.0, nw)
    y0, y1 = (D - nd, D) if at_top else (0.0, nd)
    return RoomShape(kind="l_shape", width=W, depth=D, height=height, notch=(x0, y0, x1, y1))


@dataclass(frozen=True, kw_only=True)
class RoomShell:
    """The shell's meshes with their roles, plus where its lights hang.

    Attributes:
        shape: the footprint.
        parts: ``(name, mesh)`` pairs: ``"floor"``, ``"ceiling"``, ``"wall_<k>"``.
        textures: texture kind per surface (``floor``, ``walls``, ``ceiling``).
        point_lights: ``[P, 3]`` light positions (one under the ceiling per floor rectangle).
    """

    shape: RoomShape
    parts: tuple[tuple[str, TexturedMesh], ...]
    textures: dict[str, str]
    point_lights: np.ndarray


def _surface_material(rng: np.random.Generator, kind: str, size: int) -> Material:
    texture = make_texture(kind, rng, size=size)
    return Material(colour=texture.reshape(-1, 3).mean(axis=0) / 255.0, texture=texture)


def build_room_shell(shape: RoomShape, rng: np.random.Generator, config: RoomConfig) -> RoomShell:
    """Textured floor, ceiling and walls for ``shape``.

    Args:
        shape: the room footprint.
        rng: random generator for texture kinds and their content.
        config: texture resolution.
    """
    kinds = {
        "floor": str(rng.choice(FLOOR_KINDS)),
        "walls": str(rng.choice(WALL_KINDS)),
        "ceiling": str(rng.choice(CEILING_KINDS)),
    }
    floor_mat = _surface_material(rng, kinds["floor"], config.texture_size)
    wall_mat = _surface_material(rng, kinds["walls"], config.texture_size)
    ceiling_mat = _surface_material(rng, kinds["ceiling"], config.texture_size)
    h = shape.height
    floor, ceiling = [], []
    for x0, y0, x1, y1 in shape.rects:
        # UVs in world metres (offset by the rectangle corner) keep the pattern continuous.
        floor.append(
            quad_mesh(
                np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]]),
                floor_mat,
                uv_scale_m=TEXTURE_SCALE_M[kinds["floor"]],
                uv_offset=(x0 / TEXTURE_SCALE_M[kinds["floor"]], y0 / TEXTURE_SCALE_M[kinds["floor"]]),
            )
        )
        ceiling.append(
            quad_mesh(
                np.array([[x0, y0, h], [x0, y1, h], [x1, y1, h], [x1, y0, h]]),
                ceiling_mat,
                uv_scale_m=TEXTURE_SCALE_M[kinds["ceiling"]],
            )
        )
    parts: list[tuple[str, TexturedMesh]] = [("floor", concatenate(floor)), ("ceiling", concatenate(ceiling))]
    perimeter = 0.0
    scale = TEXTURE_SCALE_M[kinds["walls"]]
    for k, wall in enumerate(shape.walls()):
        corners = np.array(
            [[*wall.start, 0.0], [*wall.end, 0.0], [*wall.end, h], [*wall.start, h]], dtype=np.float64
        )
        parts.append(
            (f"wall_{k}", quad_mesh(corners, wall_mat, uv_scale_m=scale, uv_offset=(perimeter / scale, 0)))
        )
        perimeter += wall.length
    lights = np.array([[(r[0] + r[2]) / 2, (r[1] + r[3]) / 2, h - 0.35] for r in shape.rects])
    return RoomShell(shape=shape, parts=tuple(parts), textures=kinds, point_lights=lights)
