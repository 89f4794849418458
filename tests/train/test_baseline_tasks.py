"""DD and LVSM training tasks on a tiny generated world: the loss falls, exports load, presets and CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from z3d.backbones.checkpoint import read_state_dict
from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.baselines.depth_diffusion import DepthDiffusionConfig, dd_dit_config, load_depth_diffusion
from z3d.baselines.lvsm import LVSMConfig, LVSMLossConfig, load_lvsm
from z3d.cli.train_baselines import apply_overrides
from z3d.data.mining import MiningConfig, mine_scene
from z3d.data.overlap import box_room_scene
from z3d.data.scene import write_scene
from z3d.train.dd_task import BaselineDataConfig, DDTask, DDTrainConfig, dd_toy, dd_toy_2to4
from z3d.train.loop import TrainConfig, train
from z3d.train.lvsm_task import LVSMTask, LVSMTrainConfig, lvsm_toy
from z3d.train.optim import OptimConfig
from z3d.utils.config import config_from_dict, config_to_dict

IMG = 56


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One analytic box room, 56 x 56, 8 views, with mined 1to1 and 2to4 sequences (8 of each)."""
    root = tmp_path_factory.mktemp("tiny_world")
    scene = box_room_scene("room_0", num_views=8, height=IMG, width=IMG, seed=0)
    mine_scene(write_scene(scene, root), mining_config=MiningConfig(sequences_per_anchor=1))
    return root


@pytest.fixture(scope="module")
def backbone() -> VGGT:
    torch.manual_seed(0)
    return VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=IMG)).eval()


def _train_cfg(steps: int, lr: float, batch_size: int = 4) -> TrainConfig:
    return TrainConfig(
        steps=steps,
        batch_size=batch_size,
        mixed_precision="no",
        ema_decay=0.9,
        log_every=10,
        val_every=0,
        ckpt_every=0,
        optim=OptimConfig(lr=lr, warmup_frac=0.1, constant_until_frac=0.9),
    )


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def test_dd_task_loss_falls(world: Path, backbone: VGGT, tmp_path: Path) -> None:
    config = DDTrainConfig(
        model=DepthDiffusionConfig(dit=dd_dit_config(width=32, depth=1, num_heads=2)),
        data=BaselineDataConfig(root=str(world), num_sources=1, num_targets=1, sequence_key="1to1:high"),
        train=_train_cfg(30, 3e-3),
        calibration_samples=4,
    )
    task = DDTask(config, backbone=backbone)
    result = train(task, config.train, out_dir=tmp_path, cpu=True)
    losses = [v for _, v in result.history]
    assert len(losses) == 30
    assert _mean(losses[-6:]) < 0.8 * _mean(losses[:6])
    assert 0 < len(task._cache) <= len(task.train_dataset())  # the 3DFM ran once per sample
    model = load_depth_diffusion(result.model_dir, backbone=backbone)
    assert model.standardizer.is_calibrated
    saved = read_state_dict(result.model_dir / "model.safetensors")
    assert saved and all(k.startswith(("denoiser.", "standardizer.")) for k in saved)  # no 3DFM weights


def test_dd_task_odd_targets_and_stage2(world: Path, backbone: VGGT, tmp_path: Path) -> None:
    """A 2 -> 3 batch (odd target count, on-the-fly tuples) and a stage-2 start from stage-1 weights."""
    model_cfg = DepthDiffusionConfig(dit=dd_dit_config(width=32, depth=1, num_heads=2))
    stage1 = DDTrainConfig(
        model=model_cfg,
        data=BaselineDataConfig(root=str(world), num_sources=2, num_targets=3),
        train=_train_cfg(2, 1e-3, batch_size=2),
        calibration_samples=2,
        cache_backbone_outputs=False,
    )
    first = DDTask(stage1, backbone=backbone)
    first.export(first.build_model(), tmp_path / "s1" / "model")
    stage2 = replace(stage1, init=str(tmp_path / "s1"))  # a run directory holding model/
    task = DDTask(stage2, backbone=backbone)
    model = task.build_model()
    ref = load_depth_diffusion(tmp_path / "s1" / "model", backbone=backbone)
    assert ref.standardizer.is_calibrated
    torch.testing.assert_close(model.standardizer.std, ref.standardizer.std)
    torch.testing.assert_close(model.denoiser.x_embed.weight, ref.denoiser.x_embed.weight)
    batch = task.collate([(task.train_dataset()[i], i) for i in range(2)])
    loss, details = task.loss(model, batch, seed=0)
    assert loss.shape == () and torch.isfinite(loss) and "flow_mse" in details
    bad = replace(stage2, model=DepthDiffusionConfig(dit=dd_dit_config(width=64, depth=1, num_heads=2)))
    with pytest.raises(ValueError, match="init"):
        DDTask(bad, backbone=backbone).build_model()


def test_lvsm_task_loss_falls(world: Path, tmp_path: Path) -> None:
    config = LVSMTrainConfig(
        model=LVSMConfig(patch_size=14, width=32, depth=2, num_heads=2),
        loss=LVSMLossConfig(gradient_weight=0.5),
        data=BaselineDataConfig(root=str(world), num_sources=2, num_targets=4),
        train=_train_cfg(30, 5e-3, batch_size=2),
        single_source_prob=0.5,
    )
    task = LVSMTask(config)
    result = train(task, config.train, out_dir=tmp_path, cpu=True)
    losses = [v for _, v in result.history]
    assert len(losses) == 30
    assert _mean(losses[-6:]) < 0.85 * _mean(losses[:3])
    assert load_lvsm(result.model_dir).config == config.model
    drops = [task.num_sources_for([p], seed=0, available=2) for p in range(200)]
    assert set(drops) == {1, 2} and 60 < drops.count(1) < 140  # about half the batches keep source 0 only
    assert drops == [task.num_sources_for([p], seed=0, available=2) for p in range(200)]  # replayable


def test_presets_roundtrip() -> None:
    toy_token_dim = vggt_toy_config().aggregator.token_dim
    for preset in (dd_toy(), dd_toy_2to4()):
        assert preset.model.dit.width == toy_token_dim  # Z3D's toy DiT width: the toy backbone's tokens
        assert preset.model.dit.in_dim == preset.model.patch_size**2 == 196
        assert config_from_dict(DDTrainConfig, config_to_dict(preset)) == preset
    assert (dd_toy_2to4().data.num_sources, dd_toy_2to4().data.num_targets) == (2, 4)
    preset = lvsm_toy()
    assert config_from_dict(LVSMTrainConfig, config_to_dict(preset)) == preset
    with pytest.raises(ValueError, match="single_source_prob"):
        replace(preset, single_source_prob=1.5)


def test_overrides() -> None:
    cfg = apply_overrides(
        dd_toy(), ["train.batch_size=2", "model.dit.depth=1", "data.resolution=[56,56]", "init=runs/s1/model"]
    )
    assert cfg.train.batch_size == 2 and cfg.model.dit.depth == 1
    assert cfg.data.resolution == (56, 56) and cfg.init == "runs/s1/model"
    with pytest.raises(ValueError, match="train.bogus"):
        apply_overrides(dd_toy(), ["train.bogus=1"])
    with pytest.raises(ValueError, match="train.batch_size"):
        apply_overrides(dd_toy(), ["train.batch_size=two"])
    with pytest.raises(ValueError, match="expected"):
        apply_overrides(dd_toy(), ["train.batch_size"])


def test_cli_commands(world: Path, backbone: VGGT, tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from z3d.backbones.checkpoint import save_pretrained
    from z3d.cli.train_baselines import dd_command, lvsm_command

    app = typer.Typer()
    app.command("dd")(dd_command)
    app.command("lvsm")(lvsm_command)
    save_pretrained(backbone, tmp_path / "bb", arch="vggt_toy")
    tiny = [
        f"--set={item}" for item in ("train.batch_size=2", "train.mixed_precision=no", "train.ckpt_every=1")
    ]
    tiny += [
        f"--set={item}" for item in ("calibration_samples=2", "data.resolution=null", "model.dit.width=32")
    ]
    tiny += [f"--set={item}" for item in ("model.dit.depth=1", "model.dit.num_heads=2")]
    common = ["--data", str(world), "--steps", "2"]
    runner = CliRunner()
    res = runner.invoke(
        app, ["dd", *common, "--out", str(tmp_path / "dd"), "--backbone", str(tmp_path / "bb"), *tiny]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "dd" / "model" / "model.safetensors").is_file()
    saved = json.loads((tmp_path / "dd" / "run_config.json").read_text())["config"]
    assert saved["backbone"] == str(tmp_path / "bb") and saved["data"]["root"] == str(world)
    dd_args = ["dd", *common, "--out", str(tmp_path / "dd"), "--backbone", str(tmp_path / "bb")]
    res = runner.invoke(app, [*dd_args, "--resume"])
    assert res.exit_code != 0 and "different configuration" in res.output  # the preset's DiT is not the run's
    res = runner.invoke(app, [*dd_args, *tiny, "--resume"])  # from the step-1 checkpoint, no recalibration
    assert res.exit_code == 0, res.output
    assert [json.loads(line)[0] for line in (tmp_path / "dd" / "history.jsonl").read_text().splitlines()] == [
        1,
        2,
    ]
    res = runner.invoke(app, ["dd", *common, "--out", str(tmp_path / "dd2")])
    assert res.exit_code != 0 and "--backbone" in res.output
    res = runner.invoke(
        app, ["dd", *common, "--out", str(tmp_path / "dd3"), "--preset", "dd_toy_2to4", "--print-config"]
    )
    assert res.exit_code == 0 and json.loads(res.output)["data"]["num_targets"] == 4
    assert not (tmp_path / "dd3").exists()
    lvsm_tiny = [f"--set=model.{item}" for item in ("width=32", "depth=1", "num_heads=2", "patch_size=14")]
    lvsm_tiny += [
        f"--set={item}" for item in ("train.batch_size=1", "train.mixed_precision=no", "data.resolution=null")
    ]
    res = runner.invoke(app, ["lvsm", *common, "--out", str(tmp_path / "lvsm"), *lvsm_tiny])
    assert res.exit_code == 0, res.output
    assert load_lvsm(tmp_path / "lvsm" / "model").config.width == 32


def test_dd_task_caches_the_rendered_views(world: Path, backbone: VGGT, tmp_path: Path) -> None:
    """A rays_render DD trains from the cache: the rendering's depth patches are computed once a sample."""
    dit = replace(
        dd_dit_config(width=32, depth=1, num_heads=2, camera_conditioning="rays_render"),
        prediction="sample", warp_residual=True,
    )  # fmt: skip
    config = DDTrainConfig(
        model=DepthDiffusionConfig(dit=dit),
        data=BaselineDataConfig(root=str(world), num_sources=1, num_targets=1, sequence_key="1to1:high"),
        train=_train_cfg(4, 1e-3, batch_size=2),
        calibration_samples=2,
    )
    task = DDTask(config, backbone=backbone)
    model = task.build_model()
    batch = task.collate([(task.train_dataset()[i], i) for i in range(2)])
    dd = model.dd
    taps, x0, render = task.patches(dd, batch["sample"], torch.device("cpu"))
    assert len(taps) == 1 and render is not None and render.shape == x0.shape
    key = next(iter(task._cache))
    assert len(task._cache[key]) == 3  # source tap, x0, rendering
    again = task.patches(dd, batch["sample"], torch.device("cpu"))[2]
    torch.testing.assert_close(again, render, rtol=0, atol=0)
    loss, _ = task.loss(model, batch, seed=0)
    assert torch.isfinite(loss)
    result = train(task, config.train, out_dir=tmp_path, cpu=True)
    loaded = load_depth_diffusion(result.model_dir, backbone=backbone)
    assert loaded.config.dit.camera_conditioning == "rays_render" and loaded.config.dit.warp_residual
