"""docs/train_toy.sh: finished runs are skipped, begun ones resumed, fresh ones started (z3d stubbed)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "train_toy.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


@pytest.fixture()
def env(tmp_path: Path) -> dict[str, str]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    stub = bin_dir / "z3d"
    stub.write_text('#!/usr/bin/env bash\necho "$*" >> "$Z3D_CALLS"\n')
    stub.chmod(0o755)
    return {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "Z3D_CALLS": str(tmp_path / "calls.txt"),
        "BB": str(tmp_path / "bb"),
        "D": str(tmp_path / "data"),
        "R": str(tmp_path / "runs"),
        "C": str(tmp_path / "cache"),
    }


def _run(env: dict[str, str], *steps: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    result = subprocess.run(["bash", str(SCRIPT), *steps], env=env, capture_output=True, text=True)
    calls = Path(env["Z3D_CALLS"])
    return result, calls.read_text().splitlines() if calls.is_file() else []


def test_fresh_begun_and_finished_runs(env: dict[str, str]) -> None:
    runs = Path(env["R"])
    result, calls = _run(env, "z3d_s1", "dd_s1")
    assert result.returncode == 0, result.stderr
    assert len(calls) == 2 and calls[0].startswith("train z3d --config toy --stage 1")
    assert "--features" in calls[0] and "--resume" not in calls[0]
    assert calls[1].startswith("train dd") and "--steps 2000" in calls[1]
    assert "done z3d_s1" in (runs / "train_toy.log").read_text()

    (runs / "z3d_s1" / "checkpoints" / "step_00000500").mkdir(parents=True)  # begun
    (runs / "dd_s1" / "model").mkdir(parents=True)
    (runs / "dd_s1" / "model" / "config.json").write_text("{}")  # finished
    Path(env["Z3D_CALLS"]).unlink()
    result, calls = _run(env, "z3d_s1", "dd_s1")
    assert result.returncode == 0, result.stderr
    assert len(calls) == 1 and calls[0].endswith("--resume")
    assert "skip" in result.stdout and "dd_s1" in result.stdout


def test_begun_run_without_checkpoint_resumes(env: dict[str, str]) -> None:
    """A run that stopped before its first checkpoint leaves a non-empty OUT: resumed, not refused."""
    run = Path(env["R"]) / "z3d_s1"
    run.mkdir(parents=True)
    (run / "run_config.json").write_text("{}")
    result, calls = _run(env, "z3d_s1")
    assert result.returncode == 0, result.stderr
    assert len(calls) == 1 and calls[0].endswith("--resume")


def test_finished_feature_cache_is_kept(env: dict[str, str]) -> None:
    cache = Path(env["C"]) / "toy_1to1_train"
    cache.mkdir(parents=True)
    (cache / "index.json").write_text("{}")
    result, calls = _run(env, "features_1to1")
    assert result.returncode == 0, result.stderr
    assert len(calls) == 1 and "--split test" in calls[0] and "--setting 1to1" in calls[0]


def test_stage_two_runs_on_the_fly_from_stage_one(env: dict[str, str]) -> None:
    result, calls = _run(env, "z3d_s2", "dd_s2")
    assert result.returncode == 0, result.stderr
    z3d, dd = calls
    assert "--stage 2" in z3d and "--features" not in z3d and f"--init {env['R']}/z3d_s1/model" in z3d
    assert "--preset dd_toy_2to4" in dd and f"--init {env['R']}/dd_s1/model" in dd


def test_unknown_step_is_an_error(env: dict[str, str]) -> None:
    result, calls = _run(env, "nope")
    assert result.returncode == 2 and "unknown step 'nope'" in result.stderr and not calls


def test_defaults_are_relative_to_the_repository_root(env: dict[str, str], tmp_path: Path) -> None:
    """Without BB and D the script names data/... under the repository root, wherever it starts."""
    stub = Path(env["PATH"].split(":")[0]) / "z3d"
    stub.write_text('#!/usr/bin/env bash\necho "$PWD $*" >> "$Z3D_CALLS"\n')
    defaults = {k: v for k, v in env.items() if k not in ("BB", "D")}
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    result = subprocess.run(
        ["bash", str(SCRIPT), "dd_s1"], env=defaults, cwd=elsewhere, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    (call,) = Path(env["Z3D_CALLS"]).read_text().splitlines()
    cwd, _, args = call.partition(" ")
    assert Path(cwd) == SCRIPT.parents[1]
    assert "--data data/toy112" in args and "--backbone data/checkpoints/backbone_toy_v2" in args


def test_shipped_z3d_steps_chain_stage1_into_stage2_with_the_depth_loss(env: dict[str, str]) -> None:
    result, calls = _run(env, "z3d_warp_s1", "z3d_warp_s2", "z3d_objective_ablation")
    assert result.returncode == 0, result.stderr
    assert len(calls) == 2 + 5
    s1, s2 = calls[0], calls[1]
    assert "--stage 1" in s1 and "camera_conditioning=rays_warp" in s1 and "train.steps=3000" in s1
    assert "--stage 2" in s2 and f"--init {env['R']}/warp_s1/model" in s2 and "depth_loss_weight=10.0" in s2
    assert all("train.steps=400" in c and "camera_conditioning=rays_warp" in c for c in calls[2:])
    assert any("extra_features" in c and "toy_more_1to1_train" in c for c in calls[2:])


def test_more_rooms_steps_link_render_cache_and_train(env: dict[str, str], tmp_path: Path) -> None:
    """world_600 links D's rooms and renders 400 more once; the 600-room run reads its own cache."""
    for i in range(2):
        (Path(env["D"]) / "train" / f"train_s0_{i:05d}").mkdir(parents=True)
    env = {**env, "D600": str(tmp_path / "data600")}
    result, calls = _run(env, "world_600", "features_1to1_600", "z3d_residual600_s1")
    assert result.returncode == 0, result.stderr
    assert [c.split()[:2] for c in calls] == [
        ["world", "generate"],
        ["data", "mine"],
        ["features", "--backbone"],
        ["train", "z3d"],
    ]
    assert "--start-index 200" in calls[0] and "--seed 0" in calls[0]
    linked = sorted((tmp_path / "data600" / "train").iterdir())
    assert [p.name for p in linked] == ["train_s0_00000", "train_s0_00001"]
    assert all(p.is_symlink() and p.resolve() == Path(env["D"]).resolve() / "train" / p.name for p in linked)
    assert f"--data {env['D600']}" in calls[3] and "toy_1to1_train_600" in calls[3]
    assert "model.dit.warp_residual=true" in calls[3] and "train.steps=1500" in calls[3]
    Path(env["Z3D_CALLS"]).unlink()
    result, calls = _run(env, "world_600")  # rendered once
    assert result.returncode == 0 and calls == []


def test_validation_rooms_regularisation_arms_and_ray_dd(env: dict[str, str], tmp_path: Path) -> None:
    """world_val renders the validation rooms once; the arms vary one thing each; DD gets the rays."""
    env = {**env, "D600": str(tmp_path / "data600"), "DV": str(tmp_path / "val")}
    result, calls = _run(env, "world_val", "z3d_regularisation", "dd_rays_s1", "dd_rays_s2")
    assert result.returncode == 0, result.stderr
    world, mine, steps200, lr, rooms, dd1, dd2 = calls
    assert world.startswith("world generate") and "--seed 3000" in world and "--split test" in world
    assert mine == f"data mine --root {env['DV']}"
    arms = (steps200, lr, rooms)
    assert all("model.dit.warp_residual=true" in c and "depth_loss_weight=10.0" in c for c in arms)
    assert "train.steps=200" in steps200 and "train.steps=200" not in lr + rooms
    assert "train.optim.lr=1e-4" in lr and "train.optim.lr" not in steps200 + rooms
    assert f"--data {env['D600']}" in rooms and "toy_1to1_train_600_6400" in rooms
    assert "camera_conditioning=rays_prior" in dd1 and "--steps 2000" in dd1
    assert "--preset dd_toy_2to4" in dd2 and f"--init {env['R']}/dd_rays_s1/model" in dd2
    assert "camera_conditioning=rays_prior" in dd2
    Path(env["Z3D_CALLS"]).unlink()
    result, calls = _run(env, "world_val")  # rendered once
    assert result.returncode == 0 and calls == []


def test_continued_and_three_quarter_runs_chain_their_stages(env: dict[str, str]) -> None:
    """The continuation starts from the 1200-step stage 1 with another data order; each stage 2 from its stage 1."""
    steps = ("z3d_render_one50_c2400_s1", "z3d_render_one50_c2400_s2")
    result, calls = _run(env, *steps, "z3d_render_one75_1200_s1", "z3d_render_one75_1200_s2")
    assert result.returncode == 0, result.stderr
    c1, c2, q1, q2 = calls
    assert "--stage 1" in c1 and f"--init {env['R']}/render_one50_1200_s1/model" in c1
    assert "train.steps=1200" in c1
    assert c1.index("train.seed=1") > c1.index("train.seed=0")  # the later --set wins
    assert "--stage 2" in c2 and f"--init {env['R']}/render_one50_c2400_s1/model" in c2
    assert all("train_sigma_one_fraction=0.5" in c for c in (c1, c2))
    assert "--stage 1" in q1 and "--init" not in q1 and "train.steps=1200" in q1
    assert "--stage 2" in q2 and f"--init {env['R']}/render_one75_1200_s1/model" in q2
    assert all(
        "train_sigma_one_fraction=0.75" in c and "camera_conditioning=rays_render" in c for c in (q1, q2)
    )


def test_error_head_step_fits_the_shipped_model_and_skips_a_finished_run(env: dict[str, str]) -> None:
    result, calls = _run(env, "z3d_error_head")
    assert result.returncode == 0, result.stderr
    assert calls == [
        f"train z3d-error --z3d {env['R']}/render_one75_1200_s2/model --data {env['D']} --val-data data/toy112_val "
        f"--out {env['R']}/error_head_v1 --threads 2"
    ]
    model = Path(env["R"]) / "error_head_v1" / "model"
    model.mkdir(parents=True)
    (model / "config.json").write_text("{}")
    result, again = _run(env, "z3d_error_head")
    assert result.returncode == 0 and again == calls and "finished" in result.stdout


def test_refine_step_fits_the_gated_refiner_on_the_unseen_rooms_or_the_ungated_one(
    env: dict[str, str], tmp_path: Path
) -> None:
    d600 = tmp_path / "d600" / "train"
    for i in range(600):
        (d600 / f"train_s0_{i:05d}").mkdir(parents=True)
    env = {**env, "D600": str(tmp_path / "d600"), "DU": str(tmp_path / "unseen")}
    result, calls = _run(env, "z3d_refine")
    assert result.returncode == 0, result.stderr
    assert calls == [
        f"train z3d-error --z3d toy --data {env['DU']} --val-data data/toy112_val --out {env['R']}/error_head_v3 "
        "--set max_per_scene=2 --set refine=true --set refine_max_view_gap=0.1 --threads 2"
    ]
    linked = sorted(p.name for p in (tmp_path / "unseen" / "train").iterdir())
    assert len(linked) == 400 and linked[0] == "train_s0_00200" and linked[-1] == "train_s0_00599"
    Path(env["Z3D_CALLS"]).unlink()
    result, calls = _run({**env, "GATE": ""}, "z3d_refine")
    assert result.returncode == 0, result.stderr
    assert (
        len(calls) == 1 and f"--out {env['R']}/error_head_v2 " in calls[0] and "max_view_gap" not in calls[0]
    )
