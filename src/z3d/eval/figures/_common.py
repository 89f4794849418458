"""Helpers shared by the figure makers: row and method selection, panels, atomic PNG saving.

matplotlib is imported inside the functions (no backend is chosen at import time): figures are
:class:`matplotlib.figure.Figure` objects drawn on an explicit Agg canvas, never pyplot.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from z3d.eval.records import PredictionRecord
from z3d.utils.io import atomic_path

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.image import AxesImage

TargetSelection = Literal["first", "all"]


def check_records(records: Sequence[PredictionRecord], *, figure: str) -> None:
    """``ValueError`` naming ``figure`` when there is no record to draw."""
    if len(records) == 0:
        raise ValueError(f"{figure}: no prediction records given")


def select_methods(records: Sequence[PredictionRecord], methods: Sequence[str] | None) -> list[str]:
    """The methods to draw: ``methods`` as given, or every method of the records in first-seen order.

    Raises:
        ValueError: naming a requested method that no record has.
    """
    available: list[str] = []
    for record in records:
        available += [m for m in record.methods if m not in available]
    if methods is None:
        return available
    missing = [m for m in methods if m not in available]
    if missing:
        raise ValueError(f"methods {missing}: in no prediction record (available: {available})")
    return list(methods)


def select_rows(
    records: Sequence[PredictionRecord], *, max_rows: int, targets: TargetSelection = "first"
) -> list[tuple[PredictionRecord, int]]:
    """``(record, target_idx)`` per figure row: each record's first target, or all its targets.

    At most ``max_rows`` rows, in record order.
    """
    if max_rows < 1:
        raise ValueError(f"max_rows: expected >= 1, got {max_rows}")
    if targets not in get_args(TargetSelection):
        raise ValueError(f"targets: expected one of {get_args(TargetSelection)}, got {targets!r}")
    rows: list[tuple[PredictionRecord, int]] = []
    for record in records:
        num_targets = record.gt_depth.shape[0] if targets == "all" else 1
        rows += [(record, k) for k in range(num_targets)]
    return rows[:max_rows]


def row_label(record: PredictionRecord, target_idx: int) -> str:
    return f"{record.sample_id} t{target_idx}"


def robust_max(values: Sequence[np.ndarray], *, percentile: float) -> float:
    """``percentile`` of the pooled 1-D ``values`` (finite only), at least a tiny positive number."""
    pooled = np.concatenate([np.ravel(v) for v in values]) if values else np.zeros(0)
    pooled = pooled[np.isfinite(pooled)]
    return max(float(np.percentile(pooled, percentile)), 1e-12) if pooled.size else 1.0


def new_figure(*, num_rows: float, num_cols: int, panel_size: float, dpi: int) -> Figure:
    """A constrained-layout figure of ``num_rows x num_cols`` panels on an Agg canvas.

    Its PNG is exactly ``num_cols * panel_size * dpi`` by ``num_rows * panel_size * dpi`` pixels.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(num_cols * panel_size, num_rows * panel_size), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically and return the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=fig.dpi)
    return path


def show_rgb(ax: Axes, image: np.ndarray, *, title: str | None = None) -> None:
    """Draw an RGB image in [0, 1]. Shapes: image [3, H, W]."""
    ax.imshow(np.clip(np.moveaxis(image, 0, -1), 0.0, 1.0), interpolation="nearest")
    _finish(ax, title)


def show_map(
    ax: Axes,
    values: np.ndarray,
    valid: np.ndarray,
    *,
    vmin: float,
    vmax: float,
    cmap: str,
    title: str | None = None,
) -> AxesImage:
    """Draw a scalar map with ``valid == False`` pixels black. Shapes: values, valid [H, W]."""
    from matplotlib import colormaps

    colour_map = colormaps[cmap].with_extremes(bad="black")
    image = ax.imshow(
        np.ma.masked_array(values, mask=~valid),
        cmap=colour_map,
        vmin=vmin,
        vmax=vmax,
        interpolation="nearest",
    )
    _finish(ax, title)
    return image


def show_missing(ax: Axes, *, title: str | None = None, text: str = "n/a") -> None:
    """An empty black panel for a method the row's record does not have."""
    ax.set_facecolor("black")
    ax.text(0.5, 0.5, text, color="white", ha="center", va="center", transform=ax.transAxes)
    _finish(ax, title)


def _finish(ax: Axes, title: str | None) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    if title is not None:
        ax.set_title(title, fontsize=9)
