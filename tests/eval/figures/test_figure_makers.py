"""Tests for the figure makers of z3d.eval.figures on synthetic prediction records."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from z3d.eval.figures import gradient_maps, pointcloud_renders, qualitative_grid, uncertainty_map
from z3d.eval.figures._common import select_methods, select_rows
from z3d.eval.records import PredictionRecord

DPI, PANEL = 50, 1.0  # 50-px panels keep the tests fast


def _png_size(path: Path) -> tuple[int, int]:
    assert path.is_file() and path.stat().st_size > 0
    with Image.open(path) as image:
        assert image.format == "PNG"
        return image.size


@pytest.mark.parametrize(
    ("maker", "num_cols", "num_rows"),
    [
        (qualitative_grid, 3 + 2, 2),  # source, target, GT + 2 methods; a row per record
        (gradient_maps, 1 + 2, 2 + 1.5),  # GT + 2 methods; the histogram row is 1.5 panels high
        (pointcloud_renders, 2, 2),
        (uncertainty_map, 5, 2),
    ],
)
def test_smoke(maker, num_cols, num_rows, records, tmp_path):
    out = maker(records, tmp_path / "sub" / "fig.png", panel_size=PANEL, dpi=DPI)
    assert out == tmp_path / "sub" / "fig.png"
    assert _png_size(out) == (round(num_cols * PANEL * DPI), round(num_rows * PANEL * DPI))
    assert not [p for p in out.parent.iterdir() if p.name != "fig.png"]  # no temp file left


def test_shapes(records, tmp_path):
    # targets="all": 2 records x 2 targets = 4 candidate rows, capped at max_rows=3.
    out = qualitative_grid(
        records, tmp_path / "fig.png", targets="all", max_rows=3, panel_size=PANEL, dpi=DPI
    )
    assert _png_size(out) == (5 * 50, 3 * 50)


@pytest.mark.parametrize(("targets", "max_rows", "expected"), [("first", 4, [0, 0]), ("all", 3, [0, 1, 0])])
def test_select_rows(records, targets, max_rows, expected):
    rows = select_rows(records, max_rows=max_rows, targets=targets)
    assert [k for _, k in rows] == expected
    assert rows[0][0] is records[0]
    assert select_methods(records, None) == ["Z3D", "DD"]
    assert select_methods(records, ["DD"]) == ["DD"]


def test_methods_select_columns(records, tmp_path):
    out = qualitative_grid(records, tmp_path / "q.png", methods=["DD"], max_rows=1, panel_size=PANEL, dpi=DPI)
    assert _png_size(out) == (4 * 50, 1 * 50)
    out = pointcloud_renders(
        records, tmp_path / "p.png", methods=["Z3D"], max_rows=1, panel_size=PANEL, dpi=DPI
    )
    assert _png_size(out) == (1 * 50, 1 * 50)


@pytest.mark.parametrize(
    ("maker", "num_cols"), [(qualitative_grid, 5), (gradient_maps, 3), (pointcloud_renders, 2)]
)
def test_missing_method_in_one_record_draws_placeholder(maker, num_cols, records, tmp_path):
    only_dd = dataclasses.replace(records[1], depth={"DD": records[1].depth["DD"]}, std={})
    out = maker([only_dd, records[0]], tmp_path / "fig.png", max_rows=1, panel_size=PANEL, dpi=DPI)
    assert _png_size(out)[0] == num_cols * 50


def test_pointclouds_subsample_is_deterministic(records, tmp_path):
    kwargs = {"max_rows": 1, "max_points": 50, "panel_size": PANEL, "dpi": DPI}
    a = pointcloud_renders(records, tmp_path / "a.png", **kwargs)
    b = pointcloud_renders(records, tmp_path / "b.png", **kwargs)
    assert a.read_bytes() == b.read_bytes()


def test_raises(records, tmp_path):
    no_std = [dataclasses.replace(r, std={}) for r in records]
    with pytest.raises(ValueError, match="no record has std__Z3D"):
        uncertainty_map(no_std, tmp_path / "u.png")
    with pytest.raises(ValueError, match="std__DD"):
        uncertainty_map(records, tmp_path / "u.png", method="DD")
    with pytest.raises(ValueError, match=r"methods \['LVSM'\]"):
        qualitative_grid(records, tmp_path / "q.png", methods=["LVSM"])
    with pytest.raises(ValueError, match="max_rows"):
        gradient_maps(records, tmp_path / "g.png", max_rows=0)
    with pytest.raises(ValueError, match="no prediction records"):
        pointcloud_renders([], tmp_path / "p.png")
    no_gt = [dataclasses.replace(r, gt_valid=np.zeros_like(r.gt_valid)) for r in records]
    with pytest.raises(ValueError, match="no valid GT gradient"):
        gradient_maps(no_gt, tmp_path / "g.png")
    assert not list(tmp_path.iterdir())  # failures leave no file behind


def test_invalid_gt_is_black(records: list[PredictionRecord], tmp_path):
    # One target, no GT at all: every depth panel is black, and the figure still draws.
    record = records[0]
    blank = dataclasses.replace(record, gt_valid=np.zeros_like(record.gt_valid))
    out = qualitative_grid([blank], tmp_path / "q.png", methods=["Z3D"], panel_size=2.0, dpi=50)
    with Image.open(out) as image:
        rgb = np.asarray(image.convert("RGB"))
    gt_panel = rgb[30:70, 230:270]  # the middle of the GT panel (3rd of 4 columns of 100 px)
    assert gt_panel.max() == 0


def test_panel_grid_places_square_panels_without_overlap():
    """The fixed layout: square panels inside the figure, colorbars right of their group."""
    from z3d.eval.figures._common import new_figure, panel_grid

    fig = new_figure(num_rows=2, num_cols=5, panel_size=1.5, dpi=50)
    grid = panel_grid(fig, row_labels=["a_long_row_label_that_wraps", "b"], groups=[2, 3])
    assert grid.panels.shape == (2, 5) and grid.colorbars.shape == (2, 2) and grid.footer is None
    assert fig.get_layout_engine() is None
    fig_w, fig_h = fig.get_size_inches()
    boxes = [ax.get_position() for ax in (*grid.panels.ravel(), *grid.colorbars.ravel())]
    for box in boxes:
        assert 0 <= box.x0 < box.x1 <= 1 and 0 <= box.y0 < box.y1 <= 1
    for box in (ax.get_position() for ax in grid.panels.ravel()):
        assert box.width * fig_w == pytest.approx(box.height * fig_h)  # square in inches
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert a.x1 <= b.x0 + 1e-9 or b.x1 <= a.x0 + 1e-9 or a.y1 <= b.y0 + 1e-9 or b.y1 <= a.y0 + 1e-9
    # Each group's colorbar lies right of its last panel and left of the next group's first.
    for r in range(2):
        assert grid.panels[r, 1].get_position().x1 < grid.colorbars[r, 0].get_position().x0
        assert grid.colorbars[r, 0].get_position().x1 < grid.panels[r, 2].get_position().x0
    with pytest.raises(ValueError, match="panel_grid"):
        panel_grid(fig, row_labels=[], groups=[2])


def test_uncertainty_map_adds_the_learnt_expected_error_when_every_row_has_it(records, tmp_path):
    learnt = [
        dataclasses.replace(r, expected_error={"Z3D": np.full_like(r.std["Z3D"], 0.03)}) for r in records
    ]
    out = uncertainty_map(learnt, tmp_path / "u.png", panel_size=PANEL, dpi=DPI)
    assert _png_size(out) == (6 * 50, 2 * 50)
    plain = uncertainty_map([learnt[0], records[1]], tmp_path / "p.png", panel_size=PANEL, dpi=DPI)
    assert _png_size(plain) == (5 * 50, 2 * 50)  # one row without it: the five panels
