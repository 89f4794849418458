"""Model bundles (z3d.zoo): writing (fp16), reading, resolving members and names, clear errors."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from z3d.pipeline import Z3DPipeline
from z3d.zoo import BUNDLE_NAME, read_bundle, resolve_bundle, resolve_pipeline, write_bundle


def test_bundle_members_share_the_backbone(eval_bundle):
    bundle = read_bundle(eval_bundle)
    assert set(bundle.models) == {"z3d_1to1", "z3d_2to4", "dd_1to1", "lvsm"}
    assert not (bundle.model_dir("z3d_1to1") / "backbone").exists()  # stored once
    pipe_dir, backbone_dir = resolve_pipeline(bundle.model_dir("z3d_2to4"))
    assert backbone_dir == bundle.backbone_dir
    pipe = Z3DPipeline.from_pretrained(pipe_dir)
    assert pipe.model.backbone.patch_size == 14
    with pytest.raises(KeyError, match="dd_2to4"):
        bundle.model_dir("dd_2to4")


def test_fp16_bundle_loads_strictly(eval_bundle, tmp_path):
    src = read_bundle(eval_bundle)
    out = write_bundle(
        tmp_path / "half", backbone=src.backbone_dir, models={"z3d_1to1": src.model_dir("z3d_1to1")}
    )
    weights = load_file(str(out.model_dir("z3d_1to1") / "model.safetensors"))
    assert all(v.dtype == torch.float16 for v in weights.values() if v.is_floating_point())
    assert json.loads((out.root / BUNDLE_NAME).read_text())["dtype"] == "float16"
    full = Z3DPipeline.from_pretrained(src.model_dir("z3d_1to1"))
    half = Z3DPipeline.from_pretrained(out.model_dir("z3d_1to1"))
    for (name, a), (_, b) in zip(
        full.model.denoiser.state_dict().items(), half.model.denoiser.state_dict().items()
    ):
        assert b.dtype == torch.float32, name  # cast back up on load
        torch.testing.assert_close(b, a.half().float(), rtol=0, atol=0)


def test_errors(eval_bundle, tmp_path):
    with pytest.raises(FileNotFoundError, match="bundle.json"):
        read_bundle(tmp_path)
    (tmp_path / BUNDLE_NAME).write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_bundle(tmp_path)
    (tmp_path / BUNDLE_NAME).write_text(json.dumps({"format": "z3d-bundle", "models": {"nerf": "x"}}))
    with pytest.raises(ValueError, match="unknown keys"):
        read_bundle(tmp_path)
    with pytest.raises(ValueError, match="unknown keys"):
        write_bundle(
            tmp_path / "b", backbone=read_bundle(eval_bundle).backbone_dir, models={"nerf": tmp_path}
        )
    assert not (tmp_path / "b").exists()  # nothing half-written
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no such pipeline"):
        resolve_pipeline(tmp_path / "empty" / "missing")
    with pytest.raises(FileNotFoundError):
        resolve_bundle(tmp_path / "empty" / "missing")


def test_cli_bundle_packs_models_and_scenes(eval_bundle, eval_world, tmp_path):
    from typer.testing import CliRunner

    from z3d.cli.main import app
    from z3d.data.scene import read_scene_header

    src = read_bundle(eval_bundle)
    args = ["bundle", "--out", str(tmp_path / "b"), "--backbone", str(src.backbone_dir),
            "--z3d-1to1", str(src.model_dir("z3d_1to1")), "--lvsm", str(src.model_dir("lvsm")),
            "--scenes", str(eval_world)]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    out = read_bundle(tmp_path / "b")
    assert set(out.models) == {"z3d_1to1", "lvsm"}
    scenes = sorted((out.root / "scenes" / "test").iterdir())
    assert len(scenes) == 2 and (out.root / "scenes" / "ATTRIBUTION.md").is_file()
    header = read_scene_header(scenes[0])
    assert header.sequences and "ldi" not in header.arrays and "instance" not in header.arrays
    result = CliRunner().invoke(app, args)  # a written bundle is never replaced unasked
    assert result.exit_code == 2 and "--overwrite" in result.output
    result = CliRunner().invoke(
        app, ["bundle", "--out", str(tmp_path / "b2"), "--backbone", str(tmp_path / "nowhere")]
    )
    assert result.exit_code != 0 and "nowhere" in result.output


def test_bundle_sets_the_z3d_fill(eval_bundle, tmp_path):
    from typer.testing import CliRunner

    from z3d.cli.main import app

    src = read_bundle(eval_bundle)
    args = ["bundle", "--backbone", str(src.backbone_dir), "--z3d-1to1", str(src.model_dir("z3d_1to1")),
            "--lvsm", str(src.model_dir("lvsm"))]  # fmt: skip
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "zeros"), "--z3d-fill", "zeros"])
    assert result.exit_code == 0, result.output
    out = read_bundle(tmp_path / "zeros")
    assert Z3DPipeline.from_pretrained(out.model_dir("z3d_1to1")).model.config.fill == "zeros"
    assert Z3DPipeline.from_pretrained(src.model_dir("z3d_1to1")).model.config.fill == "replicate"
    assert json.loads((out.model_dir("lvsm") / "config.json").read_text()) == json.loads(
        (src.model_dir("lvsm") / "config.json").read_text()
    )
    for fill, message in [("rendered", "--z3d-1to1: Z3DConfig.fill 'rendered' needs dit.camera_conditioning"),
                          ("nearest", "--z3d-1to1:z3d.fill: 'nearest' is not one of")]:  # fmt: skip
        result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / fill), "--z3d-fill", fill])
        assert result.exit_code != 0 and message in " ".join(result.output.split()), result.output
        assert "Traceback" not in result.output and not (tmp_path / fill).exists()  # nothing half-written


def test_bundle_sets_the_z3d_seen_tolerance(eval_bundle, tmp_path):
    from typer.testing import CliRunner

    from z3d.cli.main import app

    src = read_bundle(eval_bundle)
    args = ["bundle", "--backbone", str(src.backbone_dir), "--z3d-1to1", str(src.model_dir("z3d_1to1"))]
    result = CliRunner().invoke(
        app,
        [*args, "--out", str(tmp_path / "st"), "--z3d-seen-tolerance", "0.1", "--z3d-fill", "zeros",
         "--z3d-point-estimate", "conditional_mean"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    config = Z3DPipeline.from_pretrained(read_bundle(tmp_path / "st").model_dir("z3d_1to1")).model.config
    assert (
        config.seen_tolerance == 0.1
        and config.fill == "zeros"
        and config.point_estimate == "conditional_mean"
    )
    assert Z3DPipeline.from_pretrained(src.model_dir("z3d_1to1")).model.config.seen_tolerance is None
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "pe"), "--z3d-point-estimate", "median"])
    assert result.exit_code != 0 and "point_estimate: 'median' is not one of" in " ".join(
        result.output.split()
    )
    assert "Traceback" not in result.output and not (tmp_path / "pe").exists()
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "bad"), "--z3d-seen-tolerance", "-1"])
    assert result.exit_code != 0 and "seen_tolerance" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "bad").exists()
