"""Helpers shared by the figure makers: row and method selection, the panel layout, panels, PNG saving.

matplotlib is imported inside the functions (no backend is chosen at import time): figures are
:class:`matplotlib.figure.Figure` objects drawn on an explicit Agg canvas, never pyplot.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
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
    """A figure of ``num_rows x num_cols`` panels on an Agg canvas, with no layout engine.

    Its PNG is exactly ``num_cols * panel_size * dpi`` by ``num_rows * panel_size * dpi`` pixels.
    The makers place their axes with :func:`panel_grid`: a layout engine (constrained layout took
    50–70 % of each figure's drawing time) would re-solve the same fixed grid at every draw.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(num_cols * panel_size, num_rows * panel_size), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


@dataclass(frozen=True)
class PanelGrid:
    """The axes :func:`panel_grid` placed.

    Attributes:
        panels: ``[rows, N]`` object array of the panel axes, ``N`` the sum of the group sizes.
        colorbars: ``[rows, G]`` object array of the colorbar axes right of each group (``G`` 0
            without colorbars).
        footer: The full-width axes below the panels, or ``None`` without a footer.
    """

    panels: np.ndarray
    colorbars: np.ndarray
    footer: Axes | None


# Fixed bands of the grid, in inches. Text sizes are in points, so the bands do not scale with
# `panel_size`; the panels take what is left.
_MARGIN = 0.04  # around the figure
_GAP = 0.06  # between panels, and between rows
_TITLE_BAND = 0.26  # a 9-pt title and its 6-pt pad above the first row
_LABEL_SIZE = 8.0  # row labels (points)
_LABEL_PAD = 0.05  # between a row label and its row
_CBAR_PAD, _CBAR_WIDTH, _CBAR_TICKS = 0.05, 0.1, 0.45  # colorbar slot: 8-pt labels of <= 5 characters
_CBAR_SHRINK = 0.8  # colorbar height / row height
# Footer (a 2-D plot): room for its title, 10-pt tick labels and axis labels.
_FOOTER_TOP, _FOOTER_BOTTOM, _FOOTER_LEFT = 0.3, 0.5, 0.65


def panel_grid(
    fig: Figure,
    *,
    row_labels: Sequence[str],
    groups: Sequence[int],
    has_colorbars: bool = True,
    footer_height: float = 0.0,
    projection: Literal["3d"] | None = None,
) -> PanelGrid:
    """Square panels in rows and column groups, placed at fixed positions (no layout engine).

    From the top: a title band for the first row's titles, then one row per label; the label
    is written vertically left of its row, wrapped at ``_``, ``-`` or spaces to the row height.
    Each group of columns is followed by a colorbar slot (``has_colorbars``), a colorbar
    ``_CBAR_SHRINK`` of the row high. The panel side is the largest that fits both ways; the
    space left the other way widens the gaps evenly. A footer of ``footer_height`` inches spans
    the panel columns at the bottom.

    Args:
        fig: A figure from :func:`new_figure`.
        row_labels: One label per row.
        groups: Panels per column group, left to right.
        has_colorbars: A colorbar slot right of every group.
        footer_height: Inches of figure height kept for the footer (0: none).
        projection: Projection of the panel axes.

    Returns:
        The axes; panels have no ticks set yet.
    """
    fig_w, fig_h = fig.get_size_inches()
    num_rows, num_panels = len(row_labels), sum(groups)
    if num_rows < 1 or num_panels < 1 or min(groups) < 1:
        raise ValueError(f"panel_grid: need >= 1 row and >= 1 panel per group, got {num_rows} rows, {groups}")
    cbar_slot = _CBAR_PAD + _CBAR_WIDTH + _CBAR_TICKS if has_colorbars else 0.0
    # Between groups: a colorbar slot, or one gap without colorbars; after the last group its slot.
    fixed_w = 2 * _MARGIN + (num_panels - len(groups)) * _GAP + len(groups) * cbar_slot
    fixed_w += 0.0 if has_colorbars else (len(groups) - 1) * _GAP
    grid_h = fig_h - footer_height
    fixed_h = 2 * _MARGIN + _TITLE_BAND + (num_rows - 1) * _GAP

    # The wrapped labels set the band width, which sets the side the labels wrap to: iterate.
    lines = [[label] for label in row_labels]
    for _ in range(3):
        band = max(len(ls) for ls in lines) * _LABEL_SIZE * 1.25 / 72 + _LABEL_PAD
        side = max(min((fig_w - fixed_w - band) / num_panels, (grid_h - fixed_h) / num_rows), 0.05)
        wrapped = [_wrap(fig, label, width=0.95 * side) for label in row_labels]
        if wrapped == lines:
            break
        lines = wrapped

    # Slack (the side is limited one way) is spread over the cells, as a grid of equal cells
    # holding centred square panels would: wider gaps, not one empty band.
    slack_w = max(fig_w - fixed_w - band - num_panels * side, 0.0) / num_panels
    slack_h = max(grid_h - fixed_h - num_rows * side, 0.0) / num_rows
    left = _MARGIN + band + slack_w / 2  # left edge of the first panel
    top = fig_h - _MARGIN - _TITLE_BAND - slack_h / 2  # top edge of the first row

    def rect(x: float, y: float, w: float, h: float) -> tuple[float, float, float, float]:
        return x / fig_w, y / fig_h, w / fig_w, h / fig_h  # inches -> figure fractions

    panels = np.empty((num_rows, num_panels), dtype=object)
    colorbars = np.empty((num_rows, len(groups) if has_colorbars else 0), dtype=object)
    for r, label_lines in enumerate(lines):
        y = top - (r + 1) * side - r * (_GAP + slack_h)  # bottom of the row
        x, c = left, 0  # x: left edge of the next panel
        for g, size in enumerate(groups):
            for _ in range(size):
                panels[r, c] = fig.add_axes(rect(x, y, side, side), projection=projection)
                x, c = x + side + _GAP + slack_w, c + 1
            x -= _GAP + slack_w  # back to the right edge of the group's last panel
            right = x
            if has_colorbars:
                cbar_h = _CBAR_SHRINK * side
                colorbars[r, g] = fig.add_axes(
                    rect(x + _CBAR_PAD, y + (side - cbar_h) / 2, _CBAR_WIDTH, cbar_h)
                )
                x += cbar_slot
            x += (0.0 if has_colorbars else _GAP) + slack_w
        fig.text(
            (left - _LABEL_PAD) / fig_w,
            (y + side / 2) / fig_h,
            "\n".join(label_lines),
            fontsize=_LABEL_SIZE,
            rotation=90,
            ha="right",
            va="center",
            multialignment="center",
        )
    footer = None
    if footer_height > 0:
        x0 = max(left, _FOOTER_LEFT)
        height = max(footer_height - _FOOTER_TOP - _FOOTER_BOTTOM, 0.05)
        footer = fig.add_axes(rect(x0, _FOOTER_BOTTOM, right - x0, height))
    return PanelGrid(panels=panels, colorbars=colorbars, footer=footer)


def _wrap(fig: Figure, text: str, *, width: float) -> list[str]:
    """``text`` split into lines of at most ``width`` inches at ``_``, ``-`` or spaces.

    A piece longer than ``width`` stays whole on its own line.
    """
    from matplotlib.font_manager import FontProperties

    renderer, font = fig.canvas.get_renderer(), FontProperties(size=_LABEL_SIZE)

    def inches(s: str) -> float:
        return renderer.get_text_width_height_descent(s, font, ismath=False)[0] / fig.dpi

    lines = [""]
    for piece in re.findall(r"[^_\- ]*[_\- ]?", text)[:-1]:  # the pattern also matches "" at the end
        if lines[-1] and inches(lines[-1] + piece.rstrip()) > width:
            lines[-1] = lines[-1].rstrip()
            lines.append("")
        lines[-1] += piece
    return [line.rstrip() for line in lines]


def add_colorbar(fig: Figure, image: AxesImage, cax: Axes) -> None:
    """A colorbar of ``image`` in the slot ``cax`` of :func:`panel_grid`.

    Its tick labels are 8 pt; when the largest tick is below 0.1 or from 10^4 the ticks share a
    power of ten written above the bar, so no label is wider than the slot (5 characters).
    """
    from matplotlib.ticker import ScalarFormatter

    colorbar = fig.colorbar(image, cax=cax)
    formatter = ScalarFormatter()
    formatter.set_powerlimits((-2, 4))
    colorbar.formatter = formatter
    cax.tick_params(labelsize=8)
    # The power of ten starts over the bar and runs right, over the label slot, not the panels.
    cax.yaxis.get_offset_text().set(fontsize=8, horizontalalignment="left", x=0.0)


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
