"""Tests for ``z3d figures`` (z3d.cli.figures) through the top-level command tree."""

from __future__ import annotations

import dataclasses

from PIL import Image
from typer.testing import CliRunner

from z3d.cli.main import app
from z3d.eval.records import save_record

runner = CliRunner()


def test_smoke(eval_dir):
    result = runner.invoke(app, ["figures", "--eval-dir", str(eval_dir), "--max-rows", "1", "--export"])
    assert result.exit_code == 0, result.output
    out = eval_dir / "figures"
    for name in ("qualitative.png", "gradients.png", "pointclouds.png", "uncertainty.png"):
        assert str(out / name) in result.output
        with Image.open(out / name) as image:
            assert image.size[0] > 100 and image.size[1] > 100
    exports = sorted(p.name for p in (out / "exports").iterdir())
    assert "scene-a_gt.ply" in exports and "scene-b_t1_dd.png" in exports


def test_methods_and_out(eval_dir, records, tmp_path):
    for record in records:  # no std anywhere: no uncertainty figure
        save_record(eval_dir / "predictions" / f"{record.sample_id}.npz", dataclasses.replace(record, std={}))
    out = tmp_path / "figs"
    result = runner.invoke(
        app, ["figures", "--eval-dir", str(eval_dir), "--out", str(out), "--methods", "DD", "--max-rows", "1"]
    )
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["gradients.png", "pointclouds.png", "qualitative.png"]


def test_raises(tmp_path, eval_dir):
    (tmp_path / "empty" / "predictions").mkdir(parents=True)
    result = runner.invoke(app, ["figures", "--eval-dir", str(tmp_path / "empty")])
    assert result.exit_code != 0
    assert "no prediction records" in result.output and "predictions" in result.output
    result = runner.invoke(app, ["figures", "--eval-dir", str(eval_dir), "--methods", "LVSM"])
    assert result.exit_code != 0 and "LVSM" in result.output
    (eval_dir / "predictions" / "broken.npz").write_text("not a zip")
    result = runner.invoke(app, ["figures", "--eval-dir", str(eval_dir)])
    assert result.exit_code != 0 and "broken.npz" in result.output
    assert not (eval_dir / "figures").exists()
