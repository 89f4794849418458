"""Z3D training: loss falls end to end (then `z3d predict` runs), feature cache == on the fly,
exact resume, 2-process equivalence, stage-2 init, presets and config overrides."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from PIL import Image
from typer.testing import CliRunner

from z3d.backbones.checkpoint import save_pretrained
from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.data.dataset import SceneDataset
from z3d.data.mining import mine_scene
from z3d.data.overlap import box_room_scene
from z3d.data.scene import read_scene, write_scene
from z3d.train.features import FeatureCache, encode_features
from z3d.train.loop import TrainConfig
from z3d.train.optim import OptimConfig
from z3d.train.z3d_task import (
    Z3DTask,
    Z3DTrainConfig,
    resolve_train_config,
    run_z3d_training,
    z3d_toy_stage1,
    z3d_vggt1b_stage1,
    z3d_vggt1b_stage2,
)
from z3d.utils.config import save_config

pytestmark = pytest.mark.usefixtures("one_thread")


def _cli(*commands) -> typer.Typer:
    app = typer.Typer()
    for name, fn in commands:
        app.command(name)(fn)
    return app


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> dict[str, Path]:
    """3 train + 1 test box-room scenes (56², mined), a random tiny VGGT and a 1to1 feature cache."""
    from z3d.cli.train_z3d import features_command

    root = tmp_path_factory.mktemp("z3d_toy")
    for i in range(3):
        mine_scene(
            write_scene(box_room_scene(f"room{i}", num_views=8, height=56, width=56, seed=i), root / "data")
        )
    test_scene = box_room_scene("held_out", num_views=8, height=56, width=56, seed=11, split="test")
    mine_scene(write_scene(test_scene, root / "data"))
    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56)).eval()
    save_pretrained(backbone, root / "backbone", arch="vggt_toy")
    app = _cli(("features", features_command), ("noop", lambda: None))
    args = [
        "features",
        "--backbone",
        str(root / "backbone"),
        "--data",
        str(root / "data"),
        "--out",
        str(root / "cache"),
    ]
    result = CliRunner().invoke(app, [*args, "--shard-size", "16", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    return {"root": root, "data": root / "data", "backbone": root / "backbone", "cache": root / "cache"}


def _config(toy, *, features: bool = True, **train) -> Z3DTrainConfig:
    base = z3d_toy_stage1(token_dim=64)
    tc = dict(
        steps=12, batch_size=4, mixed_precision="no", log_every=5, val_every=0, ckpt_every=0, ema_decay=0.9,
    )  # fmt: skip
    tc.update(train)
    tc["optim"] = OptimConfig(lr=tc.pop("lr", 2e-3))
    return replace(
        base,
        backbone=str(toy["backbone"]),
        model=replace(base.model, dit=replace(base.model.dit, depth=2, num_heads=2)),
        data=replace(
            base.data,
            root=str(toy["data"]),
            resolution=None,
            features=str(toy["cache"]) if features else None,
        ),
        train=TrainConfig(**tc),
        calibration_samples=16,
    )


def _losses(history) -> torch.Tensor:
    return torch.tensor([v for _, v in history])


# -- end to end ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(toy) -> Path:
    out = toy["root"] / "run_e2e"
    config = _config(toy, steps=200, batch_size=8, val_every=100, val_batches=1, log_every=20, lr=3e-3)
    config = replace(config, data=replace(config.data, val_features=str(toy["cache"])))
    result = run_z3d_training(config, out_dir=out, cpu=True)
    losses = _losses(result.history)
    assert len(losses) == 200
    start, end = float(losses[:30].mean()), float(losses[-30:].mean())
    assert end < 0.7 * start, f"training loss fell only from {start:.3f} to {end:.3f}"
    return out


def test_train_end_to_end_then_predict(toy, trained, tmp_path):
    from z3d.cli.predict import predict

    assert (trained / "model" / "config.json").is_file() and (trained / "logs").is_dir()
    assert json.loads((trained / "run_config.json").read_text())["config"]["train"]["steps"] == 200
    scene = read_scene(toy["data"] / "test" / "held_out")
    for i in range(2):
        Image.fromarray(np.asarray(scene.images[i])).save(tmp_path / f"view{i}.png")
    targets = {
        "targets": [
            {
                "name": f"view{j}",
                "cam_from_world": scene.cam_from_world[j].tolist(),
                "K": scene.K[j].tolist(),
                "width": 56,
                "height": 56,
            }
            for j in (2, 3, 5)
        ],  # fmt: skip
        "sources": [
            {"image": f"view{i}.png", "cam_from_world": scene.cam_from_world[i].tolist()} for i in range(2)
        ],
    }
    (tmp_path / "targets.json").write_text(json.dumps(targets))
    args = [
        "--images",
        str(tmp_path / "view0.png"),
        str(tmp_path / "view1.png"),
        "--targets",
        str(tmp_path / "targets.json"),
    ]
    args += [
        "--checkpoint",
        str(trained / "model"),
        "--out",
        str(tmp_path / "pred"),
        "--steps",
        "8",
        "--precision",
        "no",
        "--fov-tolerance",  # a backbone trained for a few steps estimates no usable field of view
        "inf",
    ]
    result = CliRunner().invoke(_cli(("predict", predict), ("noop", lambda: None)), ["predict", *args])
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "pred" / "predictions.json").read_text())
    assert manifest["scale_source"] == "source_poses"
    assert [t["name"] for t in manifest["targets"]] == ["view2", "view3", "view5"]
    depth = np.load(tmp_path / "pred" / "view2_depth.npy")
    assert (
        depth.shape == (56, 56)
        and depth.dtype == np.float32
        and np.isfinite(depth).all()
        and (depth > 0).all()
    )


def test_stage2_starts_from_stage1(toy, trained):
    from z3d.pipeline import Z3DPipeline

    stage1 = Z3DPipeline.from_pretrained(trained / "model", mixed_precision="no").model
    base = _config(toy, features=False, steps=2, batch_size=2)
    config = replace(base, stage=2, init=str(trained), data=replace(base.data, num_sources=2, num_targets=4))
    task = Z3DTask(config, device="cpu")
    module = task.build_model()
    reference = stage1.denoiser.state_dict()
    for name, value in module.denoiser.state_dict().items():
        torch.testing.assert_close(value, reference[name], rtol=0, atol=0)
    torch.testing.assert_close(module.standardizer.std, stage1.standardizer.std)  # kept, not recalibrated
    batch = task.collate([(task.train_dataset()[i], i) for i in range(2)])
    assert batch.target_images.shape[1] == 4
    loss, _ = task.loss(module, batch, seed=0)
    assert torch.isfinite(loss)


# -- features, resume, processes -----------------------------------------------------------------
def test_feature_cache_matches_backbone(toy):
    cache = FeatureCache(toy["cache"])
    dataset = SceneDataset(toy["data"], "train", num_sources=1, num_targets=1, load_ldi=False)
    assert len(cache) == len(dataset) and cache.grid == (4, 4) and cache.num_taps == 4
    backbone = Z3DTask(_config(toy), device="cpu").load_backbone()
    for i in (0, len(cache) - 1):
        sample = dataset[i]
        taps, tokens, grid = encode_features(
            backbone, sample.sources.images[None], sample.targets.images[None]
        )
        item = cache[i]
        torch.testing.assert_close(item.target_tokens, tokens[0], rtol=1e-5, atol=1e-5)
        for a, b in zip(item.source_taps, taps):
            torch.testing.assert_close(a, b[0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(item.cam_from_world_tgt, sample.targets.cam_from_world)


def test_feature_cache_resume_and_plan_check(toy, tmp_path):
    from z3d.cli.train_z3d import features_command

    out = tmp_path / "cache"
    shutil.copytree(toy["cache"], out)
    shard = out / "shards" / "shard_00001.safetensors"
    before = {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()}
    shard.unlink()
    (out / "index.json").unlink()  # an interrupted write
    app = _cli(("features", features_command), ("noop", lambda: None))
    args = [
        "features",
        "--backbone",
        str(toy["backbone"]),
        "--data",
        str(toy["data"]),
        "--out",
        str(out),
        "--shard-size",
        "16",
    ]
    assert CliRunner().invoke(app, [*args, "--device", "cpu"]).exit_code == 0
    after = {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()}
    assert shard.is_file() and (out / "index.json").is_file()
    assert all(after[n] == before[n] for n in before if n != shard.name)  # completed shards kept
    result = CliRunner().invoke(app, [*args, "--device", "cpu", "--setting", "2to4"])
    assert result.exit_code != 0 and "different plan" in result.output


def test_cache_and_on_the_fly_give_the_same_loss(toy, tmp_path):
    cached = run_z3d_training(_config(toy, steps=3), out_dir=tmp_path / "cached", cpu=True)
    live = run_z3d_training(_config(toy, steps=3, features=False), out_dir=tmp_path / "live", cpu=True)
    torch.testing.assert_close(_losses(live.history), _losses(cached.history), rtol=1e-4, atol=1e-5)


def test_resume_reproduces_uninterrupted_run(toy, tmp_path):
    config = _config(toy, steps=12, ckpt_every=4)
    full = run_z3d_training(config, out_dir=tmp_path / "full", cpu=True).history

    class Killed(RuntimeError):
        pass

    def kill_at_10(step, _loss):
        if step == 10:
            raise Killed

    with pytest.raises(Killed):
        run_z3d_training(config, out_dir=tmp_path / "cut", cpu=True, on_step=kill_at_10)
    assert (tmp_path / "cut" / "checkpoints" / "step_00000008").is_dir()
    resumed = run_z3d_training(config, out_dir=tmp_path / "cut", resume=True, cpu=True).history
    assert [s for s, _ in resumed] == list(range(1, 13))
    torch.testing.assert_close(_losses(resumed), _losses(full), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="different configuration"):
        run_z3d_training(
            replace(config, calibration_samples=8), out_dir=tmp_path / "cut", resume=True, cpu=True
        )


@pytest.mark.slow
def test_two_processes_match_one(toy, tmp_path, free_port):
    if shutil.which("accelerate") is None:
        pytest.skip("accelerate CLI not installed")
    config = _config(toy, features=False, steps=4, batch_size=2)
    save_config(config, tmp_path / "two.json")
    # accelerate 1.16 runs `--cpu --num_processes 2` as ONE process; --multi_gpu with CUDA hidden
    # starts two, which Accelerator(cpu=True) runs as MULTI_CPU (gloo). See tests/train/test_loop.py.
    cmd = [
        "accelerate", "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(free_port()),
        "-m", "z3d.cli.train_z3d",
        "--config", str(tmp_path / "two.json"), "--out", str(tmp_path / "two"), "--cpu",
    ]  # fmt: skip
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "eff. batch 4" in proc.stdout + proc.stderr  # really two processes
    one = run_z3d_training(
        replace(config, train=replace(config.train, batch_size=4)), out_dir=tmp_path / "one", cpu=True
    )
    two = [json.loads(line)[1] for line in (tmp_path / "two" / "history.jsonl").read_text().splitlines()]
    torch.testing.assert_close(torch.tensor(two), _losses(one.history), rtol=1e-4, atol=1e-5)


# -- configuration --------------------------------------------------------------------------------
def test_presets_and_effective_batch():
    s1, s2 = z3d_vggt1b_stage1(), z3d_vggt1b_stage2()
    assert (s1.data.num_sources, s1.data.num_targets, s2.data.num_sources, s2.data.num_targets) == (
        1,
        1,
        2,
        4,
    )
    assert (s1.effective_batch, s1.train.steps, s2.effective_batch, s2.train.steps) == (
        128,
        98_000,
        32,
        156_000,
    )
    assert (
        s1.train.optim.lr == 2e-4 and s1.train.optim.betas == (0.9, 0.95) and s1.train.optim.weight_decay == 0
    )
    assert s1.train.ema_decay == 0.9995 and s1.model.dit.width == 2048 and s1.data.resolution == (518, 518)
    assert resolve_train_config(s1, num_processes=8).grad_accum == 1
    assert resolve_train_config(s1, num_processes=1).grad_accum == 8
    assert resolve_train_config(s2, num_processes=2).grad_accum == 4
    with pytest.raises(ValueError, match="effective_batch"):
        resolve_train_config(s1, num_processes=3)
    with pytest.raises(ValueError, match="2048"):
        z3d_vggt1b_stage1(token_dim=64)


def test_config_resolution_and_overrides(toy, tmp_path):
    from z3d.cli.train_z3d import build_run_config

    config = build_run_config(
        "toy", stage=2, data=toy["data"], backbone=toy["backbone"],
        overrides=["train.steps=7", "model.dit.depth=1", "data.resolution=[56,56]", "model.fill=zeros"],
    )  # fmt: skip
    assert config.stage == 2 and (config.data.num_sources, config.data.num_targets) == (2, 4)
    assert config.model.dit.width == config.model.dit.in_dim == 64  # the backbone's token dim
    assert (
        config.model.backbone_arch == "vggt_toy" and config.train.steps == 7 and config.model.dit.depth == 1
    )
    assert config.data.resolution == (56, 56) and config.model.fill == "zeros"
    with pytest.raises(ValueError, match="train.stepz"):
        build_run_config("toy", overrides=["train.stepz=3"])
    with pytest.raises(ValueError, match="model.fill"):
        build_run_config("toy", overrides=["model.fill=bogus"])
    with pytest.raises(ValueError, match="neither a preset"):
        build_run_config("nope")
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({"preset": "toy", "train": {"steps": 3}, "data": {"num_targets": 2}}))
    assert build_run_config(str(partial)).train.steps == 3
    partial.write_text(json.dumps({"preset": "toy", "train": {"stepz": 3}}))
    with pytest.raises(ValueError, match="stepz"):
        build_run_config(str(partial))
    save_config(config, tmp_path / "full.json")
    assert build_run_config(str(tmp_path / "full.json")) == config


def test_train_command_wiring(toy, tmp_path):
    from z3d.cli.train_z3d import z3d_command

    app = _cli(("z3d", z3d_command), ("noop", lambda: None))
    args = [
        "z3d",
        "--config",
        "toy",
        "--data",
        str(toy["data"]),
        "--backbone",
        str(toy["backbone"]),
        "--out",
        str(tmp_path / "run"),
    ]
    args += [
        "--features",
        str(toy["cache"]),
        "--cpu",
        "--set",
        "train.steps=2",
        "--set",
        "train.batch_size=2",
    ]
    args += [
        "--set",
        "train.mixed_precision=no",
        "--set",
        "data.resolution=null",
        "--set",
        "calibration_samples=4",
    ]
    args += ["--set", "model.dit.depth=1"]
    printed = CliRunner().invoke(app, [*args, "--print-config"])
    assert printed.exit_code == 0 and json.loads(printed.output)["train"]["steps"] == 2
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "run" / "model" / "model.safetensors").is_file()
    bad = CliRunner().invoke(app, [*args, "--set", "train.nope=1"])
    assert bad.exit_code != 0 and "train.nope" in bad.output


def test_checkpoint_export_equals_the_run_ending_there(toy, tmp_path):
    """`z3d train z3d-export` writes the pipeline a run writes at that step, and names bad input."""
    from z3d.cli.train_z3d import z3d_command, z3d_export_command
    from z3d.pipeline import Z3DPipeline

    app = _cli(("z3d", z3d_command), ("z3d-export", z3d_export_command))
    base = ["z3d", "--config", "toy", "--data", str(toy["data"]), "--backbone", str(toy["backbone"])]
    base += ["--features", str(toy["cache"]), "--cpu", "--set", "train.batch_size=2"]
    base += ["--set", "train.mixed_precision=no", "--set", "data.resolution=null"]
    base += ["--set", "calibration_samples=4", "--set", "model.dit.depth=1", "--set", "train.ema_decay=0.5"]
    base += ["--set", "train.optim.lr=0.002", "--set", "train.optim.warmup_frac=0.0"]
    base += ["--set", "train.optim.constant_until_frac=1.0", "--set", "train.val_every=0"]
    # The same run stopped after 2 steps (its own export) vs the 4-step run's step-2 checkpoint.
    short = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "short"), "--set", "train.steps=2"])
    assert short.exit_code == 0, short.output
    run = tmp_path / "run"
    full = CliRunner().invoke(
        app, [*base, "--out", str(run), "--set", "train.steps=4", "--set", "train.ckpt_every=2"]
    )  # fmt: skip
    assert full.exit_code == 0, full.output
    result = CliRunner().invoke(
        app, ["z3d-export", "--run", str(run), "--step", "2", "--out", str(tmp_path / "e2")]
    )
    assert result.exit_code == 0, result.output
    exported = Z3DPipeline.from_pretrained(tmp_path / "e2").model
    expected = Z3DPipeline.from_pretrained(tmp_path / "short" / "model").model
    final = Z3DPipeline.from_pretrained(run / "model").model
    for key, value in expected.denoiser.state_dict().items():
        torch.testing.assert_close(exported.denoiser.state_dict()[key], value, msg=key)
    torch.testing.assert_close(exported.standardizer.mean, expected.standardizer.mean)
    moved = final.denoiser.state_dict()
    assert any(not torch.equal(moved[k], v) for k, v in exported.denoiser.state_dict().items())  # steps 3-4
    again = CliRunner().invoke(
        app, ["z3d-export", "--run", str(run), "--step", "2", "--out", str(tmp_path / "e2")]
    )
    assert again.exit_code == 2 and "--overwrite" in again.output  # nothing overwritten unasked
    missing = CliRunner().invoke(
        app, ["z3d-export", "--run", str(run), "--step", "3", "--out", str(tmp_path / "x")]
    )
    assert (
        missing.exit_code == 2
        and "no checkpoint at step 3" in missing.output
        and not (tmp_path / "x").exists()
    )
    no_run = CliRunner().invoke(
        app, ["z3d-export", "--run", str(tmp_path / "nope"), "--out", str(tmp_path / "y")]
    )
    assert no_run.exit_code == 2 and "run_config.json" in no_run.output


# -- the decoded-depth loss and several caches --------------------------------------------------
def test_decoded_depth_loss_is_zero_at_the_true_tokens_and_reaches_the_denoiser(toy):
    from z3d.train.z3d_task import decoded_log_depth_residual

    def decoded_depth_loss(*args, **kwargs):
        return decoded_log_depth_residual(*args, **kwargs).abs().mean()

    task = Z3DTask(_config(toy), device="cpu")
    model = task.build_model().z3d
    item = FeatureCache(toy["cache"])[0]
    tokens = item.target_tokens[None]  # [1, S_tgt, P, C]
    taps = [t[None] for t in item.source_taps]
    exact = model.standardizer.normalize(tokens).clone().requires_grad_(True)
    zero = decoded_depth_loss(model, exact, tokens, grid=item.grid, sources=taps)
    assert float(zero.detach()) < 1e-6
    off = (exact.detach() + 3.0 * torch.randn_like(exact)).requires_grad_(True)
    loss = decoded_depth_loss(model, off, tokens, grid=item.grid, sources=taps)
    assert float(loss.detach()) > 100 * max(float(zero.detach()), 1e-7)
    loss.backward()
    assert off.grad is not None and float(off.grad.abs().sum()) > 0


@pytest.mark.parametrize("weight", ["depth_loss_weight", "depth_grad_loss_weight"])
def test_decoded_depth_terms_add_to_the_loss(toy, tmp_path, weight):
    """The L1 and the gradient-matching term of the decoded log-depth residual each add to the loss."""
    plain = run_z3d_training(_config(toy, steps=2), out_dir=tmp_path / "plain", cpu=True)
    config = replace(_config(toy, steps=2), **{weight: 1.0})
    with_term = run_z3d_training(config, out_dir=tmp_path / "term", cpu=True)
    # same init, batch, σ and noise at step 1: the total is the velocity MSE plus a positive term
    assert _losses(with_term.history)[0] > _losses(plain.history)[0] + 1e-5
    with pytest.raises(ValueError, match=weight):
        replace(config, **{weight: -1.0})


def test_depth_l1_is_free_of_what_the_view_alignment_removes():
    """The "scale" L1 ignores a per-view depth factor, "affine" a factor and a shift; neither ignores structure."""
    from z3d.train.z3d_task import depth_l1

    gen = torch.Generator().manual_seed(0)
    log_d = 1.0 + 0.3 * torch.randn(2, 3, 8, 8, generator=gen)  # [B, S, H, W]
    d = log_d.exp()
    factor = torch.tensor([1.7, 0.6, 2.5]).view(1, 3, 1, 1)  # one per view
    scaled, shifted = (d * factor).log() - log_d, (d * factor + 0.4).log() - log_d
    assert float(depth_l1(scaled)) > 0.4  # the plain L1 pays for the scale
    assert float(depth_l1(scaled, "scale")) < 1e-6
    assert float(depth_l1(shifted, "scale")) > 1e-3  # a shift is not a log offset
    assert float(depth_l1(shifted, "affine", log_reference=log_d)) < 1e-4
    noisy = (d * (1 + 0.1 * torch.randn(d.shape, generator=gen)) * factor + 0.4).log() - log_d
    structure = depth_l1(noisy, "affine", log_reference=log_d)
    assert 0.03 < float(structure) < 0.15  # ~ E|0.1 N(0, 1)| = 0.08 is left
    x = noisy.clone().requires_grad_(True)
    depth_l1(x, "affine", log_reference=log_d).backward()
    assert x.grad is not None and float(x.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="log_reference"):
        depth_l1(noisy, "affine")
    with pytest.raises(ValueError, match="invariance"):
        depth_l1(noisy, "shift")


@pytest.mark.parametrize("invariance", ["scale", "affine"])
def test_depth_loss_invariance_is_wired_into_the_loss(toy, tmp_path, invariance):
    """The same run with another invariance of the decoded-depth L1 gives another first loss."""
    base = replace(_config(toy, steps=1), depth_loss_weight=1.0)
    plain = run_z3d_training(base, out_dir=tmp_path / "plain", cpu=True)
    other = run_z3d_training(
        replace(base, depth_loss_invariance=invariance), out_dir=tmp_path / invariance, cpu=True
    )
    assert abs(_losses(other.history)[0] - _losses(plain.history)[0]) > 1e-6
    with pytest.raises(ValueError, match="depth_loss_invariance"):
        replace(base, depth_loss_invariance="shift")


def test_x0_weighting_is_the_velocity_mse_times_sigma_squared(toy):
    """`flow_loss_weighting="x0"`: the clean-token MSE, σ² times the velocity MSE of the same draw."""
    from z3d.diffusion.schedules import sample_training_sigmas

    task = Z3DTask(_config(toy), device="cpu")
    module = task.build_model()
    batch = task.collate([(task.train_dataset()[0], 0)])

    def generators() -> list[torch.Generator]:
        return [torch.Generator().manual_seed(11)]

    velocity = module(batch, generators())
    module.flow_loss_weighting = "x0"
    x0 = module(batch, generators())
    S, P, C = batch.target_tokens.shape[1:]
    flow = module.z3d.config.flow
    sigma = sample_training_sigmas(
        1, shift=flow.resolve_shift(num_views=S, num_tokens=P, dim=C), config=flow, generator=generators()[0]
    )  # fmt: skip  # the draw the loss made first
    torch.testing.assert_close(x0, velocity * float(sigma[0]) ** 2, rtol=1e-4, atol=1e-7)
    configured = Z3DTask(replace(_config(toy), flow_loss_weighting="x0"), device="cpu").build_model()
    assert configured.flow_loss_weighting == "x0"  # the run config reaches the module
    with pytest.raises(ValueError, match="flow_loss_weighting"):
        replace(_config(toy), flow_loss_weighting="snr")


def test_extra_feature_caches_are_appended_in_order(toy, tmp_path):
    from z3d.train.features import FeatureCaches

    one = FeatureCache(toy["cache"])
    both = FeatureCaches([one, FeatureCache(toy["cache"])])
    assert len(both) == 2 * len(one) and both.grid == one.grid
    torch.testing.assert_close(both[len(one) + 3].target_tokens, one[3].target_tokens)
    with pytest.raises(IndexError):
        both[len(both)]
    config = _config(toy, steps=1)
    config = replace(config, data=replace(config.data, extra_features=(str(toy["cache"]),)))
    assert len(Z3DTask(config, device="cpu").train_dataset()) == 2 * len(one)
    assert (
        len(run_z3d_training(config, out_dir=tmp_path / "run", cpu=True).history) == 1
    )  # calibrates, trains
    alone = replace(config, data=replace(config.data, features=None))
    with pytest.raises(ValueError, match="extra_features"):
        Z3DTask(alone, device="cpu").train_dataset()


# -- rays_render: the tokens of the rendered target views ------------------------------------------
@pytest.fixture(scope="module")
def render_cache(toy) -> Path:
    from z3d.cli.train_z3d import features_command

    out = toy["root"] / "cache_render"
    app = _cli(("features", features_command), ("noop", lambda: None))
    args = ["features", "--backbone", str(toy["backbone"]), "--data", str(toy["data"]), "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--shard-size", "16", "--device", "cpu", "--render-tokens"])
    assert result.exit_code == 0, result.output
    return out


def _render_config(toy, cache: Path | None, **train) -> Z3DTrainConfig:
    config = _config(toy, features=cache is not None, **train)
    dit = replace(
        config.model.dit, camera_conditioning="rays_render", prediction="sample", warp_residual=True
    )
    data = replace(config.data, features=None if cache is None else str(cache))
    return replace(config, model=replace(config.model, dit=dit), data=data)


def test_render_token_cache_holds_the_rendered_views_tokens(toy, render_cache):
    from z3d.model import render_target_tokens

    cache, plain = FeatureCache(render_cache), FeatureCache(toy["cache"])
    assert cache.index["render_tokens"] is True and "render_tokens" not in plain.index
    assert plain[0].render_tokens is None
    dataset = SceneDataset(toy["data"], "train", num_sources=1, num_targets=1, load_ldi=False)
    backbone = Z3DTask(_config(toy), device="cpu").load_backbone()
    sample, item = dataset[5], cache[5]
    torch.testing.assert_close(item.target_tokens, plain[5].target_tokens)  # the rest is the plain cache's
    src, tgt = sample.sources, sample.targets
    depth = backbone.decode_depth([t[None] for t in item.source_taps], grid=item.grid).depth  # as cached
    expected = render_target_tokens(
        backbone, src.images[None], depth, K_src=src.K[None],
        cam_from_world_src=src.cam_from_world[None], K_tgt=tgt.K[None],
        cam_from_world_tgt=tgt.cam_from_world[None], pose_scale=item.depth_scale[None],
    )  # fmt: skip
    torch.testing.assert_close(item.render_tokens, expected[0], rtol=1e-4, atol=1e-4)
    assert (item.render_tokens - item.target_tokens).abs().mean() > 1e-3  # a rendering, not the target
    from z3d.train.features import FeatureCaches

    with pytest.raises(ValueError, match="render_tokens"):
        FeatureCaches([cache, plain])


def test_rays_render_trains_from_the_cache_as_on_the_fly(toy, render_cache, tmp_path):
    cached = run_z3d_training(
        _render_config(toy, render_cache, steps=2), out_dir=tmp_path / "cached", cpu=True
    )
    live = run_z3d_training(_render_config(toy, None, steps=2), out_dir=tmp_path / "live", cpu=True)
    torch.testing.assert_close(_losses(live.history), _losses(cached.history), rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match="--render-tokens"):
        run_z3d_training(_render_config(toy, toy["cache"], steps=1), out_dir=tmp_path / "plain", cpu=True)


def test_a_rendered_view_of_source_0_is_source_0(toy):
    """At source 0's camera the rendering is source 0's image, so its token is source 0's, encoded after it."""
    from z3d.model import encode_target_tokens, render_target_tokens

    backbone = Z3DTask(_config(toy), device="cpu").load_backbone()
    sample = SceneDataset(toy["data"], "train", num_sources=1, num_targets=1, load_ldi=False)[0]
    src = sample.sources
    depth = backbone.decode_depth(backbone.encode(src.images[None]).patch_taps(), grid=(4, 4)).depth
    tokens = render_target_tokens(
        backbone, src.images[None], depth, K_src=src.K[None], cam_from_world_src=src.cam_from_world[None],
        K_tgt=src.K[None], cam_from_world_tgt=src.cam_from_world[None], pose_scale=torch.ones(1),
    )  # fmt: skip
    torch.testing.assert_close(tokens, encode_target_tokens(backbone, src.images[None], src.images[None]))


def test_training_refuses_the_rendered_fill(tmp_path) -> None:
    """fill='rendered' is set on a trained model; a run with it is refused before it starts."""
    base = z3d_toy_stage1(token_dim=64)
    dit = replace(base.model.dit, camera_conditioning="rays_render")
    with pytest.raises(ValueError, match="model.fill: 'rendered' is an inference choice"):
        replace(base, model=replace(base.model, dit=dit, fill="rendered"))
    from z3d.cli.main import app

    args = ["train", "z3d", "--config", "toy", "--out", str(tmp_path / "run"), "--print-config",
            "--set", "model.dit.camera_conditioning=rays_render", "--set", "model.fill=rendered"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code != 0 and "'rendered' is an inference choice" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()
