"""Contact sheets of generated scenes: RGB, depth and LDI layers side by side (PIL only)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from z3d.data.scene import Scene


def colourise_depth(depth: np.ndarray, *, max_depth: float | None = None) -> np.ndarray:
    """Map z-depth to a perceptual colour ramp (invalid = 0 is black).

    Shapes:
        depth [H, W] -> [H, W, 3] uint8.
    """
    depth = np.asarray(depth, dtype=np.float64)
    valid = depth > 0
    top = max_depth if max_depth is not None else (float(depth[valid].max()) if valid.any() else 1.0)
    x = np.clip(depth / max(top, 1e-9), 0.0, 1.0)
    # A small hand-made ramp (dark blue -> teal -> yellow), close to viridis.
    stops = np.array(
        [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
    )
    pos = x * (len(stops) - 1)
    lo = np.floor(pos).astype(int).clip(0, len(stops) - 2)
    frac = (pos - lo)[..., None]
    rgb = stops[lo] * (1 - frac) + stops[lo + 1] * frac
    rgb[~valid] = 0.0
    return rgb.astype(np.uint8)


def colourise_instances(instance: np.ndarray) -> np.ndarray:
    """A fixed pseudo-random colour per instance id (-1 = none is black).

    Shapes:
        instance [H, W] -> [H, W, 3] uint8.
    """
    ids = np.asarray(instance, dtype=np.int64)
    # Multiplicative hashing spreads neighbouring ids over distinct hues.
    hashed = (ids * 2654435761) % (2**32)
    rgb = np.stack([(hashed >> shift) & 255 for shift in (0, 8, 16)], axis=-1).astype(np.float64)
    rgb = 60 + rgb * (195 / 255)
    rgb[ids < 0] = 0
    return rgb.astype(np.uint8)


def contact_sheet(
    scenes: Sequence[Scene],
    path: Path,
    *,
    views_per_scene: int = 2,
    max_layers: int = 4,
    scale: int = 2,
) -> Path:
    """Save a grid: one row per (scene, view): RGB, depth, LDI layers 2..``max_layers``, instances.

    The depth map is LDI layer 1. Depth and all LDI layers of a row share one colour scale (the
    row's largest depth); black means no surface.

    Args:
        scenes: scenes to show (from :func:`z3d.data.scene.read_scene` or the generator).
        path: output PNG.
        views_per_scene: views per scene, spread evenly over its views.
        max_layers: LDI layers per row.
        scale: nearest-neighbour upscaling of each panel.

    Returns:
        ``path``.
    """
    from PIL import Image, ImageDraw

    rows: list[tuple[str, list[tuple[str, np.ndarray]]]] = []
    for scene in scenes:
        n = scene.images.shape[0]
        for view in np.linspace(0, n - 1, min(views_per_scene, n)).round().astype(int):
            ldi = (
                scene.ldi[view][:max_layers] if scene.ldi is not None else np.asarray(scene.depth[view])[None]
            )
            top = float(np.max(ldi)) if np.max(ldi) > 0 else 1.0
            panels = [("RGB", np.asarray(scene.images[view]))]
            panels.append(("depth = LDI 1", colourise_depth(scene.depth[view], max_depth=top)))
            panels += [(f"LDI {k + 1}", colourise_depth(ldi[k], max_depth=top)) for k in range(1, len(ldi))]
            if scene.instance is not None:
                panels.append(("instances", colourise_instances(scene.instance[view])))
            rows.append((f"{scene.name} view {view}", panels))
    if not rows:
        raise ValueError("contact_sheet: no scenes given")
    h, w = rows[0][1][0][1].shape[:2]
    ph, pw, pad, label_h = h * scale, w * scale, 4, 14
    header = max((panels for _, panels in rows), key=len)
    size = (len(header) * (pw + pad) + pad, len(rows) * (ph + pad + label_h) + pad + label_h)
    sheet = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(sheet)
    for c, (title, _) in enumerate(header):
        draw.text((pad + c * (pw + pad), 2), title, fill="black")
    for r, (label, panels) in enumerate(rows):
        y = label_h + pad + r * (ph + pad + label_h)
        draw.text((pad, y), label, fill="black")
        for c, (_, panel) in enumerate(panels):
            image = Image.fromarray(panel).resize((pw, ph), Image.NEAREST)
            sheet.paste(image, (pad + c * (pw + pad), y + label_h))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path
