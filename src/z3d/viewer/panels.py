"""The viewer's image panels: a colour-mapped map over a labelled colour bar.

The colour maps are :func:`z3d.eval.export.colorize_depth`'s (matplotlib names); the range is
the map's 2–98 % percentiles unless given, so that a ground-truth panel can share the
prediction's range. Invalid pixels (not finite, <= 0) are black.
"""

from __future__ import annotations

import numpy as np

__all__ = ["map_panel"]

_BAR_HEIGHT = 12
_LABEL_HEIGHT = 14
_MIN_WIDTH = 256


def map_panel(
    values: np.ndarray,
    *,
    cmap: str = "turbo",
    vmin: float | None = None,
    vmax: float | None = None,
    units: str = "",
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple[float, float]]:
    """A panel image of ``values`` with a colour bar and its range under it.

    Args:
        values: the map (depth or its standard deviation).
        cmap: a matplotlib colour-map name.
        vmin, vmax: the colour range (default: 2nd / 98th percentile of the valid values).
        units: appended to the bar's labels.
        valid: pixels to colour (default: finite and > 0).

    Returns:
        ``(image, (vmin, vmax))``; the image is ``uint8`` RGB, upscaled by an integer factor
        (nearest neighbour) to at least 256 pixels wide.

    Shapes:
        values, valid [H, W] -> image [k*H + 26, k*W, 3].
    """
    from PIL import Image, ImageDraw

    from z3d.eval.export import colorize_depth, depth_range

    values = np.asarray(values, dtype=np.float64)
    lo, hi = depth_range(values, valid)
    lo = lo if vmin is None else float(vmin)
    hi = hi if vmax is None else float(vmax)
    hi = hi if hi > lo else lo + 1e-6
    rgb = colorize_depth(values, vmin=lo, vmax=hi, valid=valid, cmap=cmap)  # [H, W, 3]
    k = max(1, -(-_MIN_WIDTH // rgb.shape[1]))
    rgb = np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)  # [k*H, k*W, 3]
    width = rgb.shape[1]
    ramp = np.linspace(lo, hi, width)[None].repeat(_BAR_HEIGHT, axis=0)  # [bar, W]
    bar = colorize_depth(ramp, vmin=lo, vmax=hi, valid=np.ones_like(ramp, dtype=bool), cmap=cmap)
    labels = Image.new("RGB", (width, _LABEL_HEIGHT), (255, 255, 255))
    draw = ImageDraw.Draw(labels)
    suffix = f" {units}" if units else ""
    left, mid, right = f"{lo:.3g}{suffix}", f"{0.5 * (lo + hi):.3g}", f"{hi:.3g}{suffix}"
    draw.text((2, 1), left, fill=(0, 0, 0))
    draw.text((width // 2 - 3 * len(mid), 1), mid, fill=(0, 0, 0))
    draw.text((width - 2 - 6 * len(right), 1), right, fill=(0, 0, 0))
    image = np.concatenate([rgb, bar, np.asarray(labels)], axis=0)  # [k*H + bar + label, W, 3]
    return np.ascontiguousarray(image), (lo, hi)
