"""Tests of VGGT-style backbone training: first-view normalisation, view sets, a few-step
training run whose loss falls, export/reload, the evaluation and the CLI overrides."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from z3d.backbones.checkpoint import load_pretrained
from z3d.train.backbone_task import (
    BackboneTask,
    BackboneTaskConfig,
    backbone_toy_preset,
    toy_model_config,
)
from z3d.train.loop import TrainConfig, train
from z3d.train.optim import OptimConfig

RES = 56


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def world(box_world: Path) -> Path:
    return box_world


def _tiny_task(root: Path, **kw) -> BackboneTask:
    model = toy_model_config(embed_dim=32, depth=4, num_heads=2, dpt_features=16)
    model = replace(
        model,
        aggregator=replace(
            model.aggregator, image_encoder=replace(model.aggregator.image_encoder, img_size=RES)
        ),
    )
    return BackboneTask(
        BackboneTaskConfig(data_root=str(root), min_views=2, max_views=3, model=model, epoch_length=64, **kw)
    )


def test_collate_draws_view_count_per_batch(world):
    task = _tiny_task(world)
    ds = task.train_dataset()
    counts = set()
    for start in range(0, 40, 4):
        batch = task.collate([(ds[i], i) for i in range(start, start + 4)])
        assert batch.images.shape[:2] == (4, task.num_views_for(start))
        counts.add(batch.images.shape[1])
    assert counts == {2, 3}


def test_few_step_training_loss_falls_and_exports(world, tmp_path):
    from z3d.eval.backbone import BackboneEvalConfig, evaluate_backbone

    task = _tiny_task(world)
    cfg = TrainConfig(
        steps=12,
        batch_size=2,
        optim=OptimConfig(lr=2e-3, warmup_frac=0.05, constant_until_frac=1.0),
        ema_decay=0.5,
        mixed_precision="no",
        log_every=4,
        val_every=0,
        ckpt_every=0,
        seed=0,
    )
    result = train(task, cfg, out_dir=tmp_path / "run", cpu=True)
    losses = [v for _, v in result.history]
    assert len(losses) == 12 and all(np.isfinite(losses))
    assert np.mean(losses[-4:]) < 0.8 * np.mean(losses[:4])
    model = load_pretrained(result.model_dir)  # strict load of config.json + model.safetensors
    images = torch.rand(1, 2, 3, RES, RES)
    # init_from starts a new run from the exported weights (strictly, same architecture).
    resumed = BackboneTask(replace(task.config, init_from=str(result.model_dir))).build_model()
    torch.testing.assert_close(model(images).depth, resumed.eval()(images).depth)
    other = replace(task.config.model, target_tap=0)
    with pytest.raises(ValueError, match="init_from"):
        BackboneTask(replace(task.config, model=other, init_from=str(result.model_dir))).build_model()
    metrics = evaluate_backbone(
        model, str(world), "test", config=BackboneEvalConfig(num_views=2, sets_per_scene=1)
    )
    assert metrics["num_sets"] == 2 and metrics["num_views"] == 4
    assert 0.0 <= metrics["delta1"] <= 1.0 and metrics["abs_rel"] >= 0.0
    assert {"rot_err_deg", "trans_err_deg", "fov_err_deg"} <= set(metrics)
    # The CLI command scores the same sets and writes them as JSON.
    from typer.testing import CliRunner

    from z3d.cli.eval_backbone import app

    out_json = tmp_path / "eval.json"
    args = [
        "--checkpoint",
        str(result.model_dir),
        "--data",
        str(world),
        "--views",
        "2",
        "--sets-per-scene",
        "1",
    ]
    run = CliRunner().invoke(app, [*args, "--json", str(out_json)])
    assert run.exit_code == 0, run.output
    saved = json.loads(out_json.read_text())["results"]["2"]
    assert saved["delta1"] == pytest.approx(metrics["delta1"])


def test_relative_camera_errors():
    from z3d.eval.backbone import relative_camera_errors

    def pose(angle_deg: float, t) -> torch.Tensor:
        a = np.deg2rad(angle_deg)
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = torch.tensor([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        T[:3, 3] = torch.tensor(t, dtype=torch.float64)
        return T

    gt = torch.stack([pose(0, [0, 0, 0]), pose(30, [1, 0, 0])])[None]  # [1, 2, 4, 4]
    world_shift = pose(45, [0.3, -2.0, 1.0])  # a different world frame changes nothing
    rot, trans = relative_camera_errors(gt @ world_shift, gt)
    assert rot.abs().max() < 1e-4 and trans.abs().max() < 1e-4
    pred = torch.stack([pose(0, [0, 0, 0]), pose(40, [0, 2, 0])])[None]
    rot, trans = relative_camera_errors(pred, gt)
    assert rot.item() == pytest.approx(10.0, abs=1e-4) and trans.item() == pytest.approx(90.0, abs=1e-4)


def test_preset_and_cli_overrides():
    from z3d.cli.train import apply_overrides, resolve_run_config

    preset = backbone_toy_preset()
    train_cfg, task_cfg, tree = resolve_run_config(
        preset,
        options={"train.steps": 7, "task.data_root": "/x"},
        overrides=["task.camera.gamma=0.5", "train.optim.lr=1e-3"],
    )
    assert train_cfg.steps == 7 and task_cfg.data_root == "/x" and task_cfg.camera.gamma == 0.5
    assert train_cfg.optim.lr == 1e-3 and tree["train"]["steps"] == 7
    assert task_cfg.model == preset[1].model  # the nested VGGT config survives the round trip
    with pytest.raises(ValueError, match="task.nope"):
        apply_overrides(tree, ["task.nope=1"])
    with pytest.raises(ValueError, match="expected"):
        apply_overrides(tree, ["train.steps"])
    with pytest.raises(ValueError, match="min_views"):
        resolve_run_config(preset, options={}, overrides=["task.min_views=5"])


def test_checkpoint_export_equals_the_run_ending_there(world, tmp_path):
    """`z3d train backbone-export` writes what the run exports at that step, and names bad input."""
    from typer.testing import CliRunner

    from z3d.backbones.checkpoint import read_state_dict
    from z3d.cli.train import RUN_CONFIG_NAME, app
    from z3d.utils.config import config_to_dict

    task = _tiny_task(world)
    cfg = TrainConfig(
        steps=4, batch_size=2, optim=OptimConfig(lr=2e-3, warmup_frac=0.0, constant_until_frac=1.0),
        ema_decay=0.5, mixed_precision="no", log_every=2, val_every=0, ckpt_every=2, keep_checkpoints=2, seed=0,
    )  # fmt: skip
    run = tmp_path / "run"
    run.mkdir()
    (run / RUN_CONFIG_NAME).write_text(
        json.dumps({"train": config_to_dict(cfg), "task": config_to_dict(task.config)})
    )
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "step_00000009.tmp").mkdir()  # a torn save is never picked
    # The same run stopped after 2 steps (its own export) vs the 4-step run's step-2 checkpoint.
    short = train(
        _tiny_task(world), replace(cfg, steps=2, ckpt_every=0), out_dir=tmp_path / "short", cpu=True
    )
    train(task, cfg, out_dir=run, cpu=True)
    result = CliRunner().invoke(
        app, ["backbone-export", "--run", str(run), "--step", "2", "--out", str(tmp_path / "e2")]
    )
    assert result.exit_code == 0, result.output
    exported, expected = (
        read_state_dict(tmp_path / "e2" / "model.safetensors"),
        read_state_dict(short.model_dir / "model.safetensors"),
    )
    assert exported.keys() == expected.keys()
    for key in expected:
        torch.testing.assert_close(exported[key], expected[key], msg=key)
    final = read_state_dict(run / "model" / "model.safetensors")
    assert any(not torch.equal(final[k], exported[k]) for k in final)  # steps 3-4 moved the weights
    latest = CliRunner().invoke(app, ["backbone-export", "--run", str(run), "--out", str(tmp_path / "e")])
    assert (
        latest.exit_code == 0 and "step_00000002" in latest.output
    )  # step 4 is the export, not a checkpoint
    missing = CliRunner().invoke(
        app, ["backbone-export", "--run", str(run), "--step", "3", "--out", str(tmp_path / "x")]
    )
    assert (
        missing.exit_code == 2
        and "no checkpoint at step 3" in missing.output
        and not (tmp_path / "x").exists()
    )
    no_run = CliRunner().invoke(
        app, ["backbone-export", "--run", str(tmp_path / "nope"), "--out", str(tmp_path / "y")]
    )
    assert no_run.exit_code == 2 and "run_config.json" in no_run.output
