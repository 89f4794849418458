"""The smoothness figure: depth-gradient magnitude maps and their pooled histograms.

The paper contrasts the "pronounced gradient spikes" of pixel-space depth diffusion (DD) with
Z3D's smooth latent-diffused depth; this figure shows ``|∇d|``
(:func:`z3d.eval.metrics.gradients.depth_gradient_magnitude`) per method next to the GT's, and
the distribution of the magnitudes over every record.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from z3d.eval.export import valid_depth
from z3d.eval.figures._common import (
    TargetSelection,
    add_colorbar,
    check_records,
    new_figure,
    panel_grid,
    robust_max,
    row_label,
    save_figure,
    select_methods,
    select_rows,
    show_map,
    show_missing,
)
from z3d.eval.metrics.gradients import GradientSpace, depth_gradient_magnitude, gradient_stats
from z3d.eval.records import PredictionRecord

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["gradient_maps"]

_GT = "GT"


def _magnitudes(
    record: PredictionRecord, names: Sequence[str], *, space: GradientSpace
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``|∇d|`` and its validity for the GT and each method the record has, all target views.

    The GT is differentiated on its valid pixels, a method on the pixels valid in the GT where
    its own depth is finite and positive (the pixels of the gradient metrics).

    Shapes:
        -> each (magnitude, valid) [S_tgt, H, W].
    """
    gt_ok = valid_depth(record.gt_depth, record.gt_valid)  # [S_tgt, H, W]
    maps = {_GT: (record.gt_depth, gt_ok)}
    maps |= {m: (record.depth[m], gt_ok & valid_depth(record.depth[m])) for m in names if m in record.depth}
    out = {}
    for name, (depth, ok) in maps.items():
        magnitude, valid = depth_gradient_magnitude(depth, ok, space=space)
        out[name] = (magnitude.numpy(), valid.numpy())
    return out


def gradient_maps(
    records: Sequence[PredictionRecord],
    path: str | Path,
    *,
    methods: Sequence[str] | None = None,
    max_rows: int = 4,
    targets: TargetSelection = "first",
    space: GradientSpace = "depth",
    num_bins: int = 64,
    cmap: str = "magma",
    panel_size: float = 2.0,
    dpi: int = 100,
) -> Path:
    """Gradient-magnitude maps (GT, then each method) per row, and a histogram panel below.

    Each row shares one colour scale, ``[0, p99]`` with ``p99`` the 99th percentile of the row's
    valid GT and method magnitudes, so spikes saturate visibly. The histogram panel pools the
    valid magnitudes of every target view of every record (not only the drawn rows), one curve
    per method and the GT, with one shared ``value_range`` (0 to the largest magnitude) and a
    log-scale count axis; the legend gives each mean.

    Args:
        records: Saved predictions.
        path: Output PNG.
        methods: Method columns in order (default: every method of the records).
        max_rows: Most map rows drawn.
        targets: ``first`` target view of each record, or ``all`` of them.
        space: Differentiate ``depth`` or ``log_depth``.
        num_bins: Histogram bins.
        cmap: Colour map of the magnitude maps.
        panel_size: Panel side in inches.
        dpi: PNG resolution.

    Returns:
        ``path``; the PNG is ``(1 + M) * panel_size * dpi`` pixels wide and
        ``(rows + 1.5) * panel_size * dpi`` high.

    Raises:
        ValueError: with no record, a requested method in no record, or no valid GT gradient.

    Shapes:
        per record: gt_depth and each ``depth[m]`` [S_tgt, H, W].
    """
    check_records(records, figure="gradient_maps")
    names = select_methods(records, methods)
    rows = select_rows(records, max_rows=max_rows, targets=targets)
    per_record = {id(r): _magnitudes(r, names, space=space) for r in records}
    num_cols = 1 + len(names)
    fig = new_figure(num_rows=len(rows) + 1.5, num_cols=num_cols, panel_size=panel_size, dpi=dpi)
    grid = panel_grid(
        fig,
        row_labels=[row_label(record, k) for record, k in rows],
        groups=[num_cols],
        footer_height=1.5 * panel_size,
    )
    for r, (record, k) in enumerate(rows):
        mags = per_record[id(record)]
        vmax = robust_max([mag[k][ok[k]] for mag, ok in mags.values()], percentile=99.0)
        for ax, name in zip(grid.panels[r], [_GT, *names]):
            title = f"|∇d| {name}" if r == 0 else None
            if name in mags:
                mag, ok = mags[name]
                image = show_map(ax, mag[k], ok[k], vmin=0.0, vmax=vmax, cmap=cmap, title=title)
            else:
                show_missing(ax, title=title)
        add_colorbar(fig, image, grid.colorbars[r, 0])  # the GT panel always sets `image`
    _draw_histograms(grid.footer, list(per_record.values()), [_GT, *names], num_bins)
    return save_figure(fig, path)


def _draw_histograms(
    ax: Axes, per_record: list[dict[str, tuple[np.ndarray, np.ndarray]]], names: list[str], num_bins: int
) -> None:
    """Histogram of the pooled valid magnitudes per name on ``ax`` (log counts, shared bins)."""
    pooled: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in names:
        parts = [maps[name] for maps in per_record if name in maps]
        if parts:
            pooled[name] = (
                np.concatenate([mag.ravel() for mag, _ in parts]),  # [N]
                np.concatenate([ok.ravel() for _, ok in parts]),  # [N]
            )
    if not pooled[_GT][1].any():
        raise ValueError("gradient_maps: no valid GT gradient pixel in any record (need 2x2 valid GT depth)")
    top = max(float(mag[ok].max()) for mag, ok in pooled.values() if ok.any())
    value_range = (0.0, max(top, 1e-12))
    for name, (mag, ok) in pooled.items():
        if not ok.any():
            continue  # a method with no valid pixel has no distribution to draw
        stats = gradient_stats(mag, ok, num_bins=num_bins, value_range=value_range)
        style = {"color": "black", "linewidth": 2.0} if name == _GT else {"linewidth": 1.2}
        ax.stairs(stats.histogram, stats.bin_edges, label=f"{name} (mean {stats.mean:.3g})", **style)
    ax.set_yscale("log")
    ax.set_xlabel("|∇d|")
    ax.set_ylabel("pixels")
    ax.set_title("gradient magnitudes, all records", fontsize=9)
    ax.legend(fontsize=8)
