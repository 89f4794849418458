"""Furniture layout: pieces against walls or free-standing without overlap, small items on top.

Every placed piece is kept as an axis-aligned 3D box in the world (z up, metres); two pieces
may not intersect (with a small gap), which for floor pieces is the 2D footprint test.
Rotations are multiples of 90 degrees against walls, so footprints stay axis-aligned there.
Small items stand on the ``support_height`` of tables, shelves, desks and the like (the
catalogue's ``dropOnTopElevation``); wall-mounted pieces (an ``elevation`` above the floor)
hang on walls and may sit above low furniture.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import numpy as np

from z3d.world.furniture import CatalogItem
from z3d.world.mesh import yaw_transform
from z3d.world.rooms import RoomShape, Wall

FurnitureRole = Literal["floor", "wall_mounted", "small", "skip"]
RoomTheme = Literal["Living room", "Bedroom", "Kitchen", "Office", "Bathroom"]
THEMES: tuple[RoomTheme, ...] = ("Living room", "Bedroom", "Kitchen", "Office", "Bathroom")

_SUPPORT_WORDS = frozenset(
    [
        "table",
        "desk",
        "shelf",
        "shelves",
        "bookcase",
        "bookshelf",
        "cabinet",
        "dresser",
        "counter",
        "sideboard",
        "nightstand",
        "bedside",
        "chest",
        "commode",
        "drawers",
        "drawer",
        "console",
        "cupboard",
        "buffet",
        "stand",
        "bureau",
        "worktop",
        "vanity",
        "dresser",
        "unit",
    ]
)
_NOT_SUPPORT_WORDS = frozenset(["lamp", "light", "chair", "stool", "sofa", "armchair", "bed", "plant"])
_CHAIR_WORDS = frozenset(("chair", "stool"))


@dataclass(frozen=True, kw_only=True)
class LayoutConfig:
    """What gets placed and how densely.

    Attributes:
        skip_categories: catalogue categories never used indoors.
        skip_collections: collections never used (Reallusion holds only characters).
        floor_items_per_m2: target number of floor pieces per m^2 of floor.
        max_floor_items: cap on floor pieces.
        max_floor_coverage: stop once footprints cover this fraction of the floor.
        max_small_items: cap on small items on supports.
        max_wall_items: cap on wall-mounted pieces.
        against_wall_prob: probability that a floor piece goes against a wall.
        gap_m: minimum gap between pieces.
        min_item_side_m: pieces whose largest side is below this are skipped (invisible).
        max_item_side_m: pieces with a larger footprint side are skipped.
        max_item_height_m: taller pieces are skipped.
        small_max_side_m: small items have footprint sides at most this.
        small_max_height_m: and at most this height.
        max_copies: how often one catalogue piece may be drawn as a floor piece (chairs at
            tables are extra).
        attempts: placement attempts per piece.
    """

    skip_categories: tuple[str, ...] = (
        "Doors and windows",
        "Exterior",
        "Characters",
        "Vehicles",
        "Staircases",
    )
    skip_collections: tuple[str, ...] = ("Reallusion",)
    floor_items_per_m2: float = 0.4
    max_floor_items: int = 14
    max_floor_coverage: float = 0.4
    max_small_items: int = 10
    max_wall_items: int = 3
    against_wall_prob: float = 0.8
    gap_m: float = 0.05
    min_item_side_m: float = 0.12
    max_item_side_m: float = 3.2
    max_item_height_m: float = 2.3
    small_max_side_m: float = 0.6
    small_max_height_m: float = 0.6
    max_copies: int = 2
    attempts: int = 40


@dataclass(frozen=True, kw_only=True)
class Placement:
    """A catalogue piece placed in the room.

    Attributes:
        item: the catalogue piece.
        role: how it was placed.
        world_from_asset: ``[4, 4]`` transform from the asset frame to the world.
        box: ``[2, 3]`` world axis-aligned bounds (min row, max row).
        support_idx: index of the placement it stands on (small items), else ``None``.
    """

    item: CatalogItem
    role: FurnitureRole
    world_from_asset: np.ndarray
    box: np.ndarray
    support_idx: int | None = None


def _words(name: str) -> frozenset[str]:
    return frozenset(re.findall(r"[a-z]+", name.lower()))


def classify(item: CatalogItem, config: LayoutConfig) -> FurnitureRole:
    """How a catalogue piece can be used in a room (``"skip"`` if not at all)."""
    side = max(item.width, item.depth)
    if (
        item.category in config.skip_categories
        or item.collection in config.skip_collections
        or item.door_or_window
        or max(side, item.height) < config.min_item_side_m
        or side > config.max_item_side_m
        or item.elevation + item.height > config.max_item_height_m
        or (item.category == "Lights" and item.elevation > 1.2)  # ceiling lamps
    ):
        return "skip"
    if item.elevation >= 0.3:
        return "wall_mounted"
    if side <= config.small_max_side_m and item.height <= config.small_max_height_m:
        return "small"
    return "floor"


def is_support(item: CatalogItem) -> bool:
    """Whether small items can be put on this piece (tables, shelves, desks, cabinets...)."""
    words = _words(item.name)
    return (
        bool(words & _SUPPORT_WORDS)
        and not words & _NOT_SUPPORT_WORDS
        and 0.3 <= item.support_height <= 1.3
        and item.width * item.depth >= 0.08
    )


def _is_chair(item: CatalogItem) -> bool:
    return bool(_words(item.name) & _CHAIR_WORDS) and 0.6 <= item.height <= 1.2


def _is_dining_table(item: CatalogItem) -> bool:
    return "table" in _words(item.name) and 0.6 <= item.height <= 0.85 and item.width * item.depth >= 0.45


def _footprint_half(item: CatalogItem, yaw: float) -> np.ndarray:
    """Half extents ``[2]`` of the world AABB of the item's footprint rotated by ``yaw``."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return np.array([c * item.width / 2 + s * item.depth / 2, s * item.width / 2 + c * item.depth / 2])


def _make_placement(
    item: CatalogItem,
    role: FurnitureRole,
    centre_xy: np.ndarray,
    yaw: float,
    z0: float,
    support_idx: int | None = None,
) -> Placement:
    half = _footprint_half(item, yaw)
    box = np.array([[*(centre_xy - half), z0], [*(centre_xy + half), z0 + item.height]])
    return Placement(
        item=item,
        role=role,
        world_from_asset=yaw_transform(yaw, (centre_xy[0], centre_xy[1], z0)),
        box=box,
        support_idx=support_idx,
    )


def _collides(box: np.ndarray, placed: list[Placement], gap: float, *, ignore: tuple[int, ...] = ()) -> bool:
    for k, other in enumerate(placed):
        if k in ignore:
            continue
        if (
            np.all(box[0, :2] < other.box[1, :2] + gap)
            and np.all(box[1, :2] > other.box[0, :2] - gap)
            and box[0, 2] < other.box[1, 2]
            and box[1, 2] > other.box[0, 2]
        ):
            return True
    return False


def _inside(shape: RoomShape, box: np.ndarray, margin: float) -> bool:
    return shape.contains_rect((box[0, 0], box[0, 1], box[1, 0], box[1, 1]), margin=margin)


def _wall_pose(
    wall: Wall, item: CatalogItem, rng: np.random.Generator, gap: float
) -> tuple[np.ndarray, float] | None:
    """A centre and yaw that put the item's back against ``wall`` (front facing the room)."""
    if wall.length < item.width + 2 * gap:
        return None
    direction = (wall.end - wall.start) / wall.length
    s = rng.uniform(item.width / 2 + gap, wall.length - item.width / 2 - gap)
    centre = wall.start + s * direction + wall.inward * (item.depth / 2 + 0.01)
    # Asset front is -y: rotate it onto the inward normal; snap to a multiple of 90 degrees.
    yaw = float(np.round(np.arctan2(wall.inward[0], -wall.inward[1]) / (np.pi / 2)) * (np.pi / 2))
    return centre, yaw


def _place_floor_piece(
    shape: RoomShape,
    item: CatalogItem,
    placed: list[Placement],
    rng: np.random.Generator,
    config: LayoutConfig,
    *,
    role: FurnitureRole,
) -> Placement | None:
    walls = shape.walls()
    lengths = np.array([w.length for w in walls])
    against_wall = role == "wall_mounted" or rng.random() < config.against_wall_prob
    for _ in range(config.attempts):
        if against_wall:
            wall = walls[int(rng.choice(len(walls), p=lengths / lengths.sum()))]
            pose = _wall_pose(wall, item, rng, config.gap_m)
            if pose is None:
                continue
            centre, yaw = pose
        else:
            x0, y0, x1, y1 = shape.rects[int(rng.integers(len(shape.rects)))]
            centre = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            yaw = float(rng.integers(4)) * np.pi / 2 + float(rng.uniform(-0.25, 0.25)) * (rng.random() < 0.3)
        candidate = _make_placement(item, role, centre, yaw, item.elevation)
        if _inside(shape, candidate.box, 0.005) and not _collides(candidate.box, placed, config.gap_m):
            return candidate
    return None


def _place_chairs(
    table_idx: int,
    chairs: list[CatalogItem],
    placed: list[Placement],
    shape: RoomShape,
    rng: np.random.Generator,
    config: LayoutConfig,
) -> None:
    """Put chairs on the free sides of a free-standing table, facing it."""
    table = placed[table_idx]
    centre = (table.box[0, :2] + table.box[1, :2]) / 2
    half = (table.box[1, :2] - table.box[0, :2]) / 2
    chair = chairs[int(rng.integers(len(chairs)))]
    for direction in np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64):
        if rng.random() < 0.25:
            continue
        reach = np.abs(direction) @ half + 0.55 * chair.depth / 2
        pos = centre + direction * reach
        # The chair's front (-y in the asset frame) must face the table: along -direction.
        yaw = float(np.arctan2(-direction[0], direction[1]))
        candidate = _make_placement(chair, "floor", pos, yaw, 0.0)
        if _inside(shape, candidate.box, 0.005) and not _collides(
            candidate.box, placed, config.gap_m, ignore=(table_idx,)
        ):
            placed.append(candidate)


def _place_small(
    item: CatalogItem,
    placed: list[Placement],
    supports: list[int],
    rng: np.random.Generator,
    config: LayoutConfig,
) -> Placement | None:
    for _ in range(config.attempts // 4):
        idx = supports[int(rng.integers(len(supports)))]
        support = placed[idx]
        top = support.item.support_height
        if top < support.item.height - 0.05 and item.height > 0.25:
            continue  # an inner shelf: leave room for the shelf above
        yaw = float(rng.uniform(0, 2 * np.pi))
        half = _footprint_half(item, yaw)
        lo = support.box[0, :2] + half + 0.02
        hi = support.box[1, :2] - half - 0.02
        if np.any(lo > hi):
            continue
        centre = rng.uniform(lo, hi)
        candidate = _make_placement(item, "small", centre, yaw, support.box[0, 2] + top, support_idx=idx)
        if not _collides(candidate.box, placed, 0.01, ignore=(idx,)):
            return candidate
    return None


# Share of the draws per category group: mostly the room's theme, some clutter and lamps.
_THEME_SHARE, _CATEGORY_SHARE, _OTHER_SHARE = 0.75, {"Miscellaneous": 0.12, "Lights": 0.05}, 0.08


def furniture_pool(
    items: list[CatalogItem], theme: RoomTheme, config: LayoutConfig
) -> dict[FurnitureRole, tuple[list[CatalogItem], np.ndarray]]:
    """Usable pieces per role, with sampling probabilities set per category, not per item.

    The theme's category gets most of the probability however few pieces it has, so a
    bathroom is not swamped by the many miscellaneous objects of the catalogue.
    """
    pool: dict[FurnitureRole, tuple[list[CatalogItem], np.ndarray]] = {}
    for role in ("floor", "wall_mounted", "small"):
        members = [item for item in items if classify(item, config) == role]
        categories = sorted({item.category for item in members})
        others = [c for c in categories if c != theme and c not in _CATEGORY_SHARE]
        share = {
            c: _THEME_SHARE if c == theme else _CATEGORY_SHARE.get(c, _OTHER_SHARE / max(len(others), 1))
            for c in categories
        }
        counts = {c: sum(item.category == c for item in members) for c in categories}
        weights = np.array([share[item.category] / counts[item.category] for item in members])
        pool[role] = (members, weights / weights.sum() if len(members) else weights)
    return pool


def _draw(pool: tuple[list[CatalogItem], np.ndarray], rng: np.random.Generator) -> CatalogItem | None:
    lst, weights = pool
    return lst[int(rng.choice(len(lst), p=weights))] if lst else None


def furnish(
    shape: RoomShape,
    items: list[CatalogItem],
    rng: np.random.Generator,
    config: LayoutConfig,
    *,
    theme: RoomTheme | None = None,
) -> tuple[RoomTheme, list[Placement]]:
    """Furnish a room: floor pieces first (biggest first), chairs at tables, wall pieces, small items.

    Args:
        shape: the room footprint.
        items: the catalogue to draw from.
        rng: random generator.
        config: densities and limits.
        theme: room type; drawn at random when ``None``.

    Returns:
        The theme and the placements (supports always precede what stands on them).
    """
    theme = theme if theme is not None else THEMES[int(rng.integers(len(THEMES)))]
    pool = furniture_pool(items, theme, config)
    placed: list[Placement] = []
    num_floor = min(config.max_floor_items, max(3, int(round(shape.area * config.floor_items_per_m2))))
    # Draw more candidates than needed: some do not fit, some are repeats.
    draws = [d for d in (_draw(pool["floor"], rng) for _ in range(3 * num_floor)) if d is not None]
    draws.sort(key=lambda it: -it.width * it.depth)  # big pieces first: they are the hardest to fit
    chairs = [it for it in pool["floor"][0] if _is_chair(it)]
    covered, num_placed = 0.0, 0
    copies: dict[str, int] = {}
    for item in draws:
        if num_placed >= num_floor or covered > config.max_floor_coverage * shape.area:
            break
        if copies.get(item.key, 0) >= config.max_copies:
            continue
        placement = _place_floor_piece(shape, item, placed, rng, config, role="floor")
        if placement is None:
            continue
        copies[item.key] = copies.get(item.key, 0) + 1
        placed.append(placement)
        num_placed += 1
        covered += item.width * item.depth
        at_wall = not _inside(shape, placement.box, 0.05)
        if chairs and not at_wall and _is_dining_table(item):
            _place_chairs(len(placed) - 1, chairs, placed, shape, rng, config)
    for _ in range(int(rng.integers(0, config.max_wall_items + 1))):
        item = _draw(pool["wall_mounted"], rng)
        if item is not None:
            placement = _place_floor_piece(shape, item, placed, rng, config, role="wall_mounted")
            if placement is not None:
                placed.append(placement)
    supports = [k for k, p in enumerate(placed) if p.role == "floor" and is_support(p.item)]
    if supports:
        num_small = int(rng.integers(len(supports), 3 * len(supports) + 1))
        for _ in range(min(num_small, config.max_small_items)):
            item = _draw(pool["small"], rng)
            if item is not None:
                placement = _place_small(item, placed, supports, rng, config)
                if placement is not None:
                    placed.append(placement)
    return theme, placed
