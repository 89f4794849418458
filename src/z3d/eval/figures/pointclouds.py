"""Point-cloud renders: each method's unprojected target depth against the GT points."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from z3d.eval.export import valid_depth
from z3d.eval.figures._common import check_records, new_figure, panel_grid, save_figure, select_methods
from z3d.eval.metrics.pointcloud import depth_to_world_points
from z3d.eval.records import PredictionRecord

__all__ = ["pointcloud_renders"]

_GT_COLOUR = (0.6, 0.6, 0.6)


def _camera_points(record: PredictionRecord, depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Points of all target views in the first target camera's frame, as plot axes ``(x, z, -y)``.

    Unprojection uses the GT intrinsics and poses (OpenCV ``cam_from_world``), so a method's
    points are where its depth puts the surface as seen from the query cameras. Plotting
    ``(x, z, -y)`` puts the camera's forward axis into the screen and its up axis up.

    Shapes:
        depth, valid: [S_tgt, H, W] -> [N, 3].
    """
    K = torch.from_numpy(record.K.astype(np.float64))
    cam_from_world = torch.from_numpy(record.cam_from_world.astype(np.float64))
    depth_t = torch.from_numpy(np.where(valid, depth, 1.0).astype(np.float64))
    world = depth_to_world_points(depth_t, K, cam_from_world, torch.from_numpy(valid))  # [N, 3]
    first = record.cam_from_world[0].astype(np.float64)
    cam = world @ first[:3, :3].T + first[:3, 3]  # [N, 3]
    return np.stack([cam[:, 0], cam[:, 2], -cam[:, 1]], axis=1)  # [N, 3]


def _subsample(points: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    """At most ``max_points`` rows, chosen without replacement by a fixed-seed generator."""
    if len(points) <= max_points:
        return points
    keep = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    return points[np.sort(keep)]


def _cube_limits(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and half side of a cube holding ``points`` (5 % margin), for equal axis scales."""
    lo, hi = points.min(0), points.max(0)
    return (lo + hi) / 2, max(float((hi - lo).max()) * 0.55, 1e-6)


def pointcloud_renders(
    records: Sequence[PredictionRecord],
    path: str | Path,
    *,
    methods: Sequence[str] | None = None,
    max_rows: int = 4,
    max_points: int = 4000,
    seed: int = 0,
    elev: float = 20.0,
    azim: float = -75.0,
    panel_size: float = 3.0,
    dpi: int = 100,
) -> Path:
    """One row per record, one 3D scatter per method: GT points grey, the method's coloured.

    Points come from all the record's target views (GT intrinsics and poses) and are drawn in
    the first target camera's frame. GT points are the valid GT pixels; a method's are the
    pixels valid in the GT where its depth is finite and positive. Each cloud is subsampled to
    ``max_points`` with ``seed``. A row shares one view angle and one cube of axis limits
    (fitted to the GT points, or to all points without GT); points outside it are not drawn.
    Each row is labelled with the sample id at its left; method names title the first row.

    Args:
        records: Saved predictions; the first ``max_rows`` are drawn.
        path: Output PNG.
        methods: Method columns in order (default: every method of the records).
        max_rows: Most records drawn.
        max_points: Most points per drawn cloud.
        seed: Seed of the subsampling.
        elev: Elevation of the view (degrees).
        azim: Azimuth of the view (degrees).
        panel_size: Panel side in inches.
        dpi: PNG resolution.

    Returns:
        ``path``; the PNG is ``M * panel_size * dpi`` by ``rows * panel_size * dpi`` pixels.

    Raises:
        ValueError: with no record, a requested method in no record, or ``max_rows < 1``.

    Shapes:
        per record: gt_depth and each ``depth[m]`` [S_tgt, H, W]; K [S_tgt, 3, 3];
        cam_from_world [S_tgt, 4, 4] (OpenCV world -> camera).
    """
    from matplotlib import colormaps

    check_records(records, figure="pointcloud_renders")
    if max_rows < 1:
        raise ValueError(f"max_rows: expected >= 1, got {max_rows}")
    names = select_methods(records, methods)
    rows = list(records[:max_rows])
    colours = colormaps["tab10"].colors
    fig = new_figure(num_rows=len(rows), num_cols=len(names), panel_size=panel_size, dpi=dpi)
    grid = panel_grid(
        fig,
        row_labels=[record.sample_id for record in rows],
        groups=[len(names)],
        has_colorbars=False,
        projection="3d",
    )
    for r, record in enumerate(rows):
        gt_ok = valid_depth(record.gt_depth, record.gt_valid)  # [S_tgt, H, W]
        gt_points = _camera_points(record, record.gt_depth, gt_ok)  # [N, 3]
        clouds = {
            m: _camera_points(record, record.depth[m], gt_ok & valid_depth(record.depth[m]))
            for m in names
            if m in record.depth
        }
        fitted = gt_points if len(gt_points) else np.concatenate([gt_points, *clouds.values()])  # [N, 3]
        centre, half = _cube_limits(fitted) if len(fitted) else (np.zeros(3), 1.0)
        for c, name in enumerate(names):
            ax = grid.panels[r, c]
            # GT drawn larger and first, so it stays visible around a prediction that matches it.
            layers = ((gt_points, _GT_COLOUR, 2.5), (clouds.get(name), colours[c % len(colours)], 1.0))
            for points, colour, size in layers:
                if points is None:
                    continue
                inside = np.all(np.abs(points - centre) <= half, axis=1)
                shown = _subsample(points[inside], max_points, seed)
                ax.scatter(*shown.T, s=size, color=colour, depthshade=False, linewidths=0)
            if name not in clouds:
                ax.text2D(0.5, 0.5, "n/a", ha="center", va="center", transform=ax.transAxes)
            ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half))
            ax.set_zlim(centre[2] - half, centre[2] + half)
            ax.view_init(elev=elev, azim=azim)
            ax.set(xticklabels=[], yticklabels=[], zticklabels=[])
            if r == 0:
                ax.set_title(name, fontsize=9)
    return save_figure(fig, path)
