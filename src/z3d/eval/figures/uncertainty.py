"""Uncertainty figure: a sampling method's mean depth, its per-pixel std (and learnt expected error) and its actual error."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from z3d.eval.export import depth_range, valid_depth
from z3d.eval.figures._common import (
    TargetSelection,
    add_colorbar,
    check_records,
    new_figure,
    panel_grid,
    robust_max,
    row_label,
    save_figure,
    select_rows,
    show_map,
    show_rgb,
)
from z3d.eval.records import PredictionRecord

__all__ = ["uncertainty_map"]


def uncertainty_map(
    records: Sequence[PredictionRecord],
    path: str | Path,
    *,
    method: str = "Z3D",
    max_rows: int = 4,
    targets: TargetSelection = "first",
    cmap: str = "turbo",
    std_cmap: str = "viridis",
    panel_size: float = 2.0,
    dpi: int = 100,
) -> Path:
    """Per row: target RGB, GT depth, ``method``'s mean depth, its std, and its ``|error|``.

    Only records holding both ``pred__<method>`` and ``std__<method>`` are drawn. When every
    drawn record also holds ``experr__<method>`` (Z3D's error head), its expected |error| is a
    panel between the std and the error. GT and mean share the row's GT 2–98 % depth range; std,
    expected error and ``|mean - GT|`` share one scale, ``[0, p98]`` of std and error pooled over
    the row's valid GT pixels, so a calibrated std looks like the error. Pixels without GT are
    black.

    Args:
        records: Saved predictions.
        path: Output PNG.
        method: The method whose samples gave the std (``std__<method>``).
        max_rows: Most rows drawn.
        targets: ``first`` target view of each record, or ``all`` of them.
        cmap: Depth colour map.
        std_cmap: Colour map of std and error.
        panel_size: Panel side in inches.
        dpi: PNG resolution.

    Returns:
        ``path``; the PNG is ``5 * panel_size * dpi`` (6 with the expected error) by
        ``rows * panel_size * dpi`` pixels.

    Raises:
        ValueError: with no record, or when no record has ``std__<method>``.

    Shapes:
        per record: target_images [S_tgt, 3, H, W]; gt_depth, ``depth[method]``,
        ``std[method]`` [S_tgt, H, W].
    """
    check_records(records, figure="uncertainty_map")
    with_std = [r for r in records if method in r.std and method in r.depth]
    if not with_std:
        carried = sorted({m for r in records for m in r.std})
        raise ValueError(
            f"uncertainty_map: no record has std__{method} with pred__{method} "
            f"(records carry a std for: {carried or 'no method'})"
        )
    rows = select_rows(with_std, max_rows=max_rows, targets=targets)
    learnt = all(method in record.expected_error for record, _ in rows)
    spread = 3 if learnt else 2
    fig = new_figure(num_rows=len(rows), num_cols=3 + spread, panel_size=panel_size, dpi=dpi)
    # target, GT, mean | colorbar | std, (expected error,) error | colorbar
    grid = panel_grid(fig, row_labels=[row_label(record, k) for record, k in rows], groups=[3, spread])
    axes = grid.panels
    names = (
        "target",
        "GT",
        f"{method} mean",
        f"{method} std",
        *(("expected |error|",) if learnt else ()),
        "|error|",
    )
    for r, (record, k) in enumerate(rows):
        titles = names if r == 0 else (None,) * len(names)
        gt, mean, std = record.gt_depth[k], record.depth[method][k], record.std[method][k]  # [H, W] each
        gt_ok = valid_depth(gt, record.gt_valid[k])  # [H, W]
        pred_ok = gt_ok & valid_depth(mean)
        error = np.abs(mean - gt)  # [H, W]
        std_ok = gt_ok & np.isfinite(std)
        vmin, vmax = depth_range(gt, gt_ok)
        spread_max = robust_max([error[pred_ok], std[std_ok]], percentile=98.0)
        show_rgb(axes[r, 0], record.target_images[k], title=titles[0])
        depth_image = show_map(axes[r, 1], gt, gt_ok, vmin=vmin, vmax=vmax, cmap=cmap, title=titles[1])
        show_map(axes[r, 2], mean, pred_ok, vmin=vmin, vmax=vmax, cmap=cmap, title=titles[2])
        show_map(axes[r, 3], std, std_ok, vmin=0.0, vmax=spread_max, cmap=std_cmap, title=titles[3])
        if learnt:
            expected = record.expected_error[method][k]  # [H, W]
            ok = gt_ok & np.isfinite(expected)
            show_map(axes[r, 4], expected, ok, vmin=0.0, vmax=spread_max, cmap=std_cmap, title=titles[4])
        spread_image = show_map(
            axes[r, -1], error, pred_ok, vmin=0.0, vmax=spread_max, cmap=std_cmap, title=titles[-1]
        )
        add_colorbar(fig, depth_image, grid.colorbars[r, 0])
        add_colorbar(fig, spread_image, grid.colorbars[r, 1])
    return save_figure(fig, path)
