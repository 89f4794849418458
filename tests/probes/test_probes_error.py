"""Fitting the error head on a frozen Z3D's outputs (``z3d train z3d-error``)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from z3d.pipeline import Z3DPipeline
from z3d.probes.error_task import (
    ErrorTrainConfig,
    collect_error_examples,
    error_spearman,
    predict_log_scale,
    run_error_training,
    train_error_head,
    with_error_head,
)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def render_z3d(tmp_path_factory) -> Z3DPipeline:
    """A random tiny rendered-view Z3D at the eval world's 56², saved like a trained one."""
    import dataclasses

    from z3d.backbones.vggt import VGGT, vggt_toy_config
    from z3d.diffusion.dit import dit_tiny
    from z3d.model import Z3DConfig, Z3DModel
    from z3d.pipeline import PreprocessConfig

    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56)).eval()
    dit = dataclasses.replace(dit_tiny(64, depth=1, num_heads=2), camera_conditioning="rays_render")
    model = Z3DModel(Z3DConfig(backbone_arch="vggt_toy", dit=dit, mirror_average=True), backbone)
    pipe = Z3DPipeline(model, preprocess=PreprocessConfig(target_size=56), mixed_precision="no")
    return Z3DPipeline.from_pretrained(pipe.save_pretrained(tmp_path_factory.mktemp("z3d") / "model"))


def test_examples_are_the_conditional_means_log_residual_against_the_gt(render_z3d, eval_world) -> None:
    from z3d.eval.runner import EvalConfig, iter_samples

    ex = collect_error_examples(render_z3d, eval_world, protocol="2to4", split="test", max_per_scene=1)
    assert render_z3d.model.config.mirror_average  # restored after the unmirrored collection
    samples = [
        s for _, s in iter_samples(eval_world, EvalConfig(protocol="2to4", split="test", max_per_scene=1))
    ]
    assert ex["tokens"].shape[0] == 4 * len(samples) and ex["pixels"].shape[1:] == (3, 56, 56)
    gt = torch.cat([s.targets.depth for s in samples])
    valid = ex["valid"]
    torch.testing.assert_close(ex["residual"][valid], (ex["depth"][valid].log() - gt[valid].log()))
    assert bool((ex["residual"][~valid] == 0).all()) and 0.5 < float(valid.float().mean()) <= 1
    # each sample's own noise, as z3d eval draws it: the last sample's depth is its seed's
    from z3d.eval.runner import sample_id, sample_seed
    from z3d.model import source_depth_scale

    last, saved = samples[-1], render_z3d.model.config
    scale = float(source_depth_scale(last.sources.depth[None], last.sources.valid[None])[0])
    render_z3d.model.config = replace(saved, mirror_average=False)
    try:
        depth = {
            seed: render_z3d(
                last.sources.images,
                targets_cam_from_world=last.targets.cam_from_world,
                targets_K=last.targets.K,
                source_cam_from_world=last.sources.cam_from_world,
                metric_scale=scale,
                num_steps=1,
                seed=seed,
                fov_tolerance=None,
            ).depth  # fmt: skip
            for seed in (sample_seed(0, sample_id(last.meta)), sample_seed(0, "high"))
        }
    finally:
        render_z3d.model.config = saved
    own, shared = depth.values()
    torch.testing.assert_close(ex["depth"][-4:], own)
    assert not torch.allclose(ex["depth"][-4:], shared)  # not one seed per bucket


def test_training_lowers_the_nll_and_ranks_the_error(render_z3d, eval_world) -> None:
    from z3d.heads.error import ErrorHeadConfig, laplace_nll

    ex = collect_error_examples(render_z3d, eval_world, protocol="1to1", split="test", max_per_scene=2)
    pipe = with_error_head(render_z3d, ErrorHeadConfig(token_dim=64, patch_size=14, hidden_dim=16), seed=0)
    head = pipe.model.error_head
    before = float(laplace_nll(predict_log_scale(head, ex), ex["residual"], ex["valid"]))
    history = train_error_head(
        head, ex, config=ErrorTrainConfig(steps=60, batch_size=4, lr=3e-3), log_every=30
    )
    after = float(laplace_nll(predict_log_scale(head, ex), ex["residual"], ex["valid"]))
    assert [row["step"] for row in history] == [30, 60] and after < before - 0.1
    # the constant start ranks nothing; the fitted head ranks its training views' error
    assert error_spearman(predict_log_scale(head, ex), ex) > 0.1


def test_a_run_reuses_its_examples_and_refuses_another_run(render_z3d, eval_world, tmp_path) -> None:
    from z3d.utils.io import CONFIG_NAME

    z3d_dir = tmp_path / "z3d"
    render_z3d.save_pretrained(z3d_dir)
    config = ErrorTrainConfig(protocols=("1to1",), split="test", max_per_scene=1, steps=4, batch_size=2)
    out = tmp_path / "run"
    model_dir = run_error_training(z3d_dir, eval_world, out, config=config, log=lambda _: None)
    examples = out / "examples" / "train_1to1.safetensors"
    stamp = examples.stat().st_mtime_ns
    saved = json.loads((model_dir / CONFIG_NAME).read_text())
    assert saved["z3d"]["error_head"]["token_dim"] == 64 and saved["z3d"]["mirror_average"] is True
    assert "error_head_training" in saved["metadata"]
    loaded = Z3DPipeline.from_pretrained(model_dir)
    assert loaded.model.error_head is not None
    run_error_training(z3d_dir, eval_world, out, config=config, log=lambda _: None)  # the same run
    assert examples.stat().st_mtime_ns == stamp
    other = ErrorTrainConfig(protocols=("1to1",), split="test", max_per_scene=1, steps=5, batch_size=2)
    with pytest.raises(ValueError, match="another run"):
        run_error_training(z3d_dir, eval_world, out, config=other, log=lambda _: None)
    run_error_training(z3d_dir, eval_world, out, config=other, overwrite=True, log=lambda _: None)
    assert examples.stat().st_mtime_ns == stamp  # another head, the same examples
    fewer = ErrorTrainConfig(protocols=("1to1",), split="test", max_per_scene=2, steps=5, batch_size=2)
    with pytest.raises(ValueError, match="another run"):
        run_error_training(z3d_dir, eval_world, out, config=fewer, log=lambda _: None)
    run_error_training(z3d_dir, eval_world, out, config=fewer, overwrite=True, log=lambda _: None)
    assert examples.stat().st_mtime_ns != stamp  # recollected: other samples
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(ValueError, match="not empty"):
        run_error_training(z3d_dir, eval_world, tmp_path / "full", config=config, log=lambda _: None)


def test_refiner_fitting_lowers_its_loss_and_the_run_carries_both_heads(
    render_z3d, eval_world, tmp_path
) -> None:
    from z3d.heads.refine import DepthRefiner, DepthRefinerConfig, refine_loss
    from z3d.probes.error_task import aligned_abs_rel, predict_refinement, refined_examples, train_refiner

    ex = collect_error_examples(render_z3d, eval_world, protocol="1to1", split="test", max_per_scene=2)
    torch.manual_seed(0)
    refiner = DepthRefiner(DepthRefinerConfig(token_dim=64, patch_size=14, conv_channels=8))
    assert bool((predict_refinement(refiner, ex) == 0).all())  # the identity at the start
    before = float(refine_loss(torch.zeros_like(ex["residual"]), ex["residual"], ex["valid"]))
    config = ErrorTrainConfig(refine=True, refine_steps=40, batch_size=4, refine_lr=3e-3)
    history = train_refiner(refiner, ex, config=config, val_examples=ex, log_every=20)
    delta = predict_refinement(refiner, ex)
    assert [row["step"] for row in history] == [20, 40]
    assert history[-1]["val_loss"] < before and history[-1]["val_abs_rel_unrefined"] == aligned_abs_rel(ex)
    refined = refined_examples(ex, delta)
    torch.testing.assert_close(refined["depth"], ex["depth"] * delta.exp())
    valid = ex["valid"]
    torch.testing.assert_close(
        refined["residual"][valid],
        refined["depth"][valid].log() - (ex["depth"] / ex["residual"].exp())[valid].log(),
    )

    z3d_dir = tmp_path / "z3d"
    render_z3d.save_pretrained(z3d_dir)
    run = ErrorTrainConfig(protocols=("1to1",), split="test", max_per_scene=1, steps=4, batch_size=2,
                           refine=True, refine_steps=6, refine_conv_channels=4, refine_max_delta=0.3,
                           refine_max_view_gap=0.5)  # fmt: skip
    with pytest.raises(ValueError, match="max_delta"):  # refused before collecting: nothing written
        run_error_training(z3d_dir, eval_world, tmp_path / "bad", config=replace(run, refine_max_delta=3.0),
                           log=lambda _: None)  # fmt: skip
    assert not (tmp_path / "bad").exists()
    model_dir = run_error_training(z3d_dir, eval_world, tmp_path / "run", config=run, log=lambda _: None)
    loaded = Z3DPipeline.from_pretrained(model_dir)
    assert loaded.model.refiner is not None and loaded.model.refiner.config.conv_channels == 4
    assert loaded.model.refiner.config.max_delta == 0.3 and loaded.model.refiner.config.max_view_gap == 0.5
    assert loaded.model.error_head is not None
    assert (
        "refiner_history"
        in json.loads((model_dir / "config.json").read_text())["metadata"]["error_head_training"]
    )
    # a run without refine on that model drops the refiner: its head describes the unrefined depth
    plain = ErrorTrainConfig(protocols=("1to1",), split="test", max_per_scene=1, steps=4, batch_size=2)
    again = run_error_training(model_dir, eval_world, tmp_path / "run2", config=plain, log=lambda _: None)
    assert Z3DPipeline.from_pretrained(again).model.refiner is None
    # keep_refiner: the refiner kept as it was, a new error head (here with the fill maps) for its depth
    keep = replace(plain, keep_refiner=True, fill_inputs=True)
    kept_dir = run_error_training(model_dir, eval_world, tmp_path / "run3", config=keep, log=lambda _: None)
    kept = Z3DPipeline.from_pretrained(kept_dir).model
    for name, tensor in loaded.model.refiner.state_dict().items():
        torch.testing.assert_close(kept.refiner.state_dict()[name], tensor, atol=0, rtol=0)
    assert kept.refiner.config == loaded.model.refiner.config and kept.error_head.config.fill_inputs
    record = json.loads((kept_dir / "config.json").read_text())["metadata"]["error_head_training"]
    assert "refiner_history" in record["refiner_training"] and "refiner_history" not in record
    for bad, model in ((replace(keep, refine=True), model_dir), (keep, again)):  # refitting it; none to keep
        with pytest.raises(ValueError, match="keep_refiner"):
            run_error_training(model, eval_world, tmp_path / "bad2", config=bad, log=lambda _: None)
    assert not (tmp_path / "bad2").exists()
