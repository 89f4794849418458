"""``z3d demo`` and ``z3d eval``: end to end on a tiny random bundle (the bundled toy models: test_toy_bundle)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from z3d.cli.main import app
from z3d.demo import DemoConfig, run_demo
from z3d.eval.methods import METHOD_NAMES

pytestmark = pytest.mark.usefixtures("one_thread")


def test_run_demo_writes_everything(eval_bundle, eval_world, tmp_path):
    config = DemoConfig(
        bundle=str(eval_bundle), scenes=str(eval_world), max_per_scene=1, max_scenes_records=1,
        num_steps=2, num_samples=2, z3d_num_steps=2,
    )  # fmt: skip
    result = run_demo(tmp_path, config=config)
    assert set(result.tables) == {"1to1", "2to4"}
    for protocol in ("1to1", "2to4"):
        assert set(result.tables[protocol]["test/all"]) == set(METHOD_NAMES)
        figures = tmp_path / protocol / "figures"
        for name in ("qualitative.png", "gradients.png", "pointclouds.png", "uncertainty.png"):
            assert (figures / name).stat().st_size > 0, name
        assert any(p.suffix == ".ply" for p in (figures / "exports").iterdir())
        assert any(p.suffix == ".png" for p in (figures / "exports").iterdir())
    assert all(p.exists() for p in result.files)


def test_cli_eval_and_demo(eval_bundle, eval_world, tmp_path):
    runner = CliRunner()
    args = ["eval", "--checkpoint", str(eval_bundle), "--data", str(eval_world), "--protocol", "2to4",
            "--out", str(tmp_path / "ev"), "--num-steps", "2", "--max-per-bucket", "1",
            "--methods", "Z3D,Reprojection"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "Reprojection" in (tmp_path / "ev" / "table.md").read_text()
    rows = [json.loads(line) for line in (tmp_path / "ev" / "samples.jsonl").read_text().splitlines()]
    assert {r["method"] for r in rows} == {"Z3D", "Reprojection"} and len(rows) == 4
    report = runner.invoke(app, ["eval", "report", str(tmp_path / "ev"), "--group", "high", "--metrics",
                                 "abs_rel,hole_fraction", "--out", str(tmp_path / "r.md"), "--labels", "ev"])  # fmt: skip
    assert report.exit_code == 0, report.output
    assert "ev holes" in (tmp_path / "r.md").read_text() and (tmp_path / "r.tex").is_file()
    # Missing options and unknown methods are named.
    result = runner.invoke(app, ["eval", "--data", str(eval_world)])
    assert result.exit_code != 0 and "--checkpoint" in result.output
    result = runner.invoke(app, [*args[:-1], "Z3D,NeRF"])
    assert result.exit_code != 0 and "NeRF" in result.output
    result = runner.invoke(
        app, ["demo", "--bundle", str(eval_bundle), "--scenes", str(eval_world), "--out", str(tmp_path / "d"),
              "--num-steps", "1", "--samples", "2", "--max-per-scene", "1", "--protocols", "1to1",
              "--solver", "heun", "--z3d-steps", "1"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "1to1 on the demo scenes" in result.output and "qualitative.png" in result.output
    rows = [json.loads(line) for line in (tmp_path / "d" / "1to1" / "samples.jsonl").read_text().splitlines()]
    assert {r["method"]: r["solver"] for r in rows} == {
        "Z3D": "euler", "DD": "heun", "LVSM+3DFM": None, "Reprojection": None, "3DFM oracle": None
    }  # fmt: skip
    timings = json.loads((tmp_path / "d" / "timings.json").read_text())
    assert timings["total_s"] > 0 and timings["config"]["z3d_solver"] == "euler"
    assert timings["stages_s"]["z3d/sampling"] > 0 and timings["stages_s"]["figures"] > 0


def test_cli_eval_records_the_solver(eval_bundle, eval_world, tmp_path):
    runner = CliRunner()
    args = ["eval", "--checkpoint", str(eval_bundle), "--data", str(eval_world), "--protocol", "1to1",
            "--num-steps", "2", "--max-per-bucket", "1", "--methods", "Z3D,DD"]  # fmt: skip
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "h"), "--solver", "heun"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in (tmp_path / "h" / "samples.jsonl").read_text().splitlines()]
    assert len(rows) == 4 and {r["solver"] for r in rows} == {"heun"}
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "bad"), "--solver", "rk4"])
    assert result.exit_code != 0 and "rk4" in result.output


def test_cli_eval_irls_floor_is_part_of_the_run(eval_bundle, eval_world, tmp_path):
    runner = CliRunner()
    args = ["eval", "--checkpoint", str(eval_bundle), "--data", str(eval_world), "--protocol", "1to1",
            "--max-per-bucket", "1", "--methods", "Reprojection", "--out", str(tmp_path / "f")]  # fmt: skip
    result = runner.invoke(app, [*args, "--irls-floor", "1e-3"])
    assert result.exit_code == 0, result.output
    run = json.loads((tmp_path / "f" / "run.json").read_text())
    assert run["alignment"]["eps_rel"] == 1e-3 and run["pointcloud"]["alignment"]["eps_rel"] == 1e-3
    again = runner.invoke(app, args)  # the default floor: another run in that --out
    assert again.exit_code != 0 and "--overwrite" in again.output
    for floor in ("0", "inf"):
        bad = runner.invoke(app, [*args, "--irls-floor", floor, "--overwrite"])
        assert bad.exit_code != 0 and "--irls-floor" in bad.output
