"""Qualitative grid: inputs, GT depth and every method's depth at the target camera."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from z3d.eval.export import depth_range, valid_depth
from z3d.eval.figures._common import (
    TargetSelection,
    add_colorbar,
    check_records,
    new_figure,
    panel_grid,
    row_label,
    save_figure,
    select_methods,
    select_rows,
    show_map,
    show_missing,
    show_rgb,
)
from z3d.eval.records import PredictionRecord

__all__ = ["qualitative_grid"]


def qualitative_grid(
    records: Sequence[PredictionRecord],
    path: str | Path,
    *,
    methods: Sequence[str] | None = None,
    max_rows: int = 4,
    targets: TargetSelection = "first",
    cmap: str = "turbo",
    panel_size: float = 2.0,
    dpi: int = 100,
) -> Path:
    """One row per target view: source RGB, target RGB, GT depth, then each method's depth.

    All depth panels of a row share one colour range, the 2–98th percentiles of the row's valid
    GT depth, so the methods compare at a glance; pixels without GT (and non-finite or
    non-positive predictions) are black. A method absent from a row's record draws an "n/a" panel.

    Args:
        records: Saved predictions (:func:`z3d.eval.records.load_record`).
        path: Output PNG.
        methods: Method columns in order (default: every method of the records).
        max_rows: Most rows drawn.
        targets: ``first`` target view of each record, or ``all`` of them (up to ``max_rows``).
        cmap: Depth colour map.
        panel_size: Panel side in inches.
        dpi: PNG resolution.

    Returns:
        ``path``; the PNG is ``(3 + M) * panel_size * dpi`` pixels wide and
        ``rows * panel_size * dpi`` high.

    Raises:
        ValueError: with no record, or a requested method in no record.

    Shapes:
        per record: source_images [S_src, 3, H, W]; target_images [S_tgt, 3, H, W]; gt_depth and
        each ``depth[m]`` [S_tgt, H, W].
    """
    check_records(records, figure="qualitative_grid")
    names = select_methods(records, methods)
    rows = select_rows(records, max_rows=max_rows, targets=targets)
    fig = new_figure(num_rows=len(rows), num_cols=3 + len(names), panel_size=panel_size, dpi=dpi)
    grid = panel_grid(fig, row_labels=[row_label(record, k) for record, k in rows], groups=[3 + len(names)])
    axes = grid.panels
    for r, (record, k) in enumerate(rows):
        first = r == 0
        gt_ok = valid_depth(record.gt_depth[k], record.gt_valid[k])  # [H, W]
        vmin, vmax = depth_range(record.gt_depth[k], gt_ok)
        show_rgb(axes[r, 0], record.source_images[0], title="source" if first else None)
        show_rgb(axes[r, 1], record.target_images[k], title="target" if first else None)
        image = show_map(
            axes[r, 2],
            record.gt_depth[k],
            gt_ok,
            vmin=vmin,
            vmax=vmax,
            cmap=cmap,
            title="GT" if first else None,
        )
        for c, name in enumerate(names, start=3):
            title = name if first else None
            if name not in record.depth:
                show_missing(axes[r, c], title=title)
                continue
            pred = record.depth[name][k]  # [H, W]
            show_map(
                axes[r, c], pred, gt_ok & valid_depth(pred), vmin=vmin, vmax=vmax, cmap=cmap, title=title
            )
        add_colorbar(fig, image, grid.colorbars[r, 0])
    return save_figure(fig, path)
