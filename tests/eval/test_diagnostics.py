"""Z3D diagnostics (z3d analyze z3d): identity probe, fit, σ bands, steps, std vs error."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from z3d.cli.main import app
from z3d.eval.diagnostics import (
    DiagnosticsConfig,
    diagnostics_markdown,
    identity_sample,
    run_diagnostics,
    spearman,
    view_errors,
)
from z3d.eval.runner import EvalConfig, iter_samples

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_pipeline import tiny_pipeline  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = dict(samples=2, steps=(1, 2), num_steps=2, uncertainty_samples=2, train_split="test")


def test_view_errors_skip_views_with_under_three_valid_pixels():
    from types import SimpleNamespace

    gt = torch.full((2, 2, 2), 2.0)  # [S_tgt, H, W]
    valid = torch.tensor([[[True, True], [True, True]], [[True, True], [False, False]]])
    depth = torch.tensor([[[1.0, 2.5], [float("nan"), 9.0]], [[2.0, 2.0], [2.0, 2.0]]])
    sample = SimpleNamespace(targets=SimpleNamespace(depth=gt, valid=valid))
    out = list(view_errors(sample, SimpleNamespace(depth=depth)))
    assert [v for v, _, _ in out] == [0]  # view 1 has 2 valid pixels
    _, mask, err = out[0]
    assert mask.tolist() == [[True, True], [False, True]]  # the non-finite prediction is dropped
    assert np.allclose(err, [1.0, 0.5, 7.0])


def test_identity_sample_targets_source_zero(eval_world):
    _, sample = next(iter(iter_samples(eval_world, EvalConfig(protocol="2to4", max_per_scene=1))))
    probe = identity_sample(sample)
    assert probe.targets.images.shape[0] == 1
    for name in ("images", "depth", "K", "cam_from_world"):
        assert torch.equal(getattr(probe.targets, name)[0], getattr(sample.sources, name)[0])


def test_spearman():
    x = np.arange(10.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    assert math.isnan(spearman(x, np.ones(10)))  # a constant side has no rank order


@pytest.mark.parametrize("conditioning", ["pose12", "rays_warp"])
def test_report_measures_everything(eval_world, conditioning):
    pipe = tiny_pipeline(camera_conditioning=conditioning)
    report = run_diagnostics(pipe, eval_world, DiagnosticsConfig(**SMALL))
    assert report["config"]["conditioning"] == conditioning and len(report["sample_ids"]) == 2
    idn = report["identity"]
    assert idn["samples"] == 2 and idn["z3d_abs_rel"] > 0 and idn["oracle_abs_rel"] > 0
    assert idn["ratio"] == pytest.approx(idn["z3d_abs_rel"] / idn["oracle_abs_rel"])
    fit = report["fit"]
    assert fit["train_samples"] == fit["held_out_samples"] == 2
    for split in ("train", "held_out"):
        assert fit[f"{split}_oracle_abs_rel"] > 0 and fit[f"{split}_reprojection_abs_rel"] > 0
        assert fit[f"{split}_oracle_ratio"] == pytest.approx(
            fit[f"{split}_abs_rel"] / fit[f"{split}_oracle_abs_rel"]
        )
    assert [r["steps"] for r in report["steps"]] == [1, 2]
    assert all(r["abs_rel"] > 0 for r in report["steps"])
    bands = report["sigma_bands"]
    assert len(bands) == 5 and all(np.isfinite(b["velocity_mse"]) and b["velocity_mse"] > 0 for b in bands)
    rho = report["uncertainty"]["spearman_std_error"]
    assert rho is None or -1.0 <= rho <= 1.0
    table = diagnostics_markdown(report)
    assert "identity probe" in table and "| 2 |" in table and "[0.8, 1.0)" in table
    assert "Z3D / oracle: train / held-out" in table


def test_uncertainty_row_scores_the_error_head_beside_the_std(eval_world):
    import dataclasses

    from z3d.eval.diagnostics import uncertainty
    from z3d.heads.error import ErrorHeadConfig
    from z3d.probes.error_task import with_error_head

    plain = tiny_pipeline(camera_conditioning="rays_render")
    plain.model.config = dataclasses.replace(plain.model.config, point_estimate="conditional_mean")
    samples = list(iter_samples(eval_world, EvalConfig(protocol="1to1", split="test", max_per_scene=1)))[:2]
    config = DiagnosticsConfig(**SMALL)
    assert uncertainty(plain, samples, config)["spearman_learnt_error"] is None
    pipe = with_error_head(plain, ErrorHeadConfig(token_dim=64, patch_size=14, hidden_dim=16))
    with torch.no_grad():
        for p in pipe.model.error_head.conv2.parameters():
            p.normal_(generator=torch.Generator().manual_seed(0))
    row = uncertainty(pipe, samples, config)
    assert -1.0 <= row["spearman_learnt_error"] <= 1.0
    assert row["spearman_std_error"] == uncertainty(plain, samples, config)["spearman_std_error"]
    report = {"config": {"protocol": "1to1", "split": "test", "samples": 2, "conditioning": "rays_render",
                         "uncertainty_samples": 2}, "uncertainty": row, "steps": [], "sigma_bands": [],
              "identity": {"z3d_abs_rel": 1.0, "oracle_abs_rel": 1.0, "ratio": 1.0},
              "fit": {k: 1.0 for k in ("train_abs_rel", "held_out_abs_rel", "train_oracle_abs_rel",
                                       "held_out_oracle_abs_rel", "train_reprojection_abs_rel",
                                       "held_out_reprojection_abs_rel", "train_oracle_ratio",
                                       "held_out_oracle_ratio")}}  # fmt: skip
    assert "the error head's expected abs error" in diagnostics_markdown(report)


def test_config_errors():
    with pytest.raises(ValueError, match="uncertainty_samples"):
        DiagnosticsConfig(uncertainty_samples=1)
    with pytest.raises(ValueError, match="sigma_bands"):
        DiagnosticsConfig(sigma_bands=(0.0, 0.5, 0.4))


def test_cli_writes_and_refuses_to_overwrite(eval_world, tmp_path):
    pipe = tiny_pipeline()
    model = pipe.save_pretrained(tmp_path / "model")
    out = tmp_path / "diag"
    args = ["analyze", "z3d", "--checkpoint", str(model), "--data", str(eval_world), "--out", str(out),
            "--samples", "1", "--steps", "1", "--num-steps", "1", "--train-split", "test",
            "--uncertainty-samples", "3"]  # fmt: skip
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    report = json.loads((out / "z3d_diagnostics.json").read_text())
    assert report["config"]["checkpoint"] == str(model) and (out / "z3d_diagnostics.md").is_file()
    assert report["config"]["uncertainty_samples"] == 3
    assert "std of 3 samples" in (out / "z3d_diagnostics.md").read_text()
    before = (out / "z3d_diagnostics.json").read_bytes()
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "--overwrite" in again.output
    assert (out / "z3d_diagnostics.json").read_bytes() == before


def test_patch_border_ratio_sees_blocks_and_not_smooth_depth():
    from z3d.eval.diagnostics import patch_border_ratio

    v, u = torch.meshgrid(torch.arange(28.0), torch.arange(28.0), indexing="ij")
    smooth = 1.0 + 0.01 * u + 0.02 * v  # a plane: the same steps everywhere
    assert abs(patch_border_ratio(smooth, 14) - 1.0) < 0.05
    blocks = smooth * torch.tensor([[1.0, 1.3], [0.8, 1.1]]).repeat_interleave(14, 0).repeat_interleave(14, 1)
    assert patch_border_ratio(blocks, 14) > 5.0
    with pytest.raises(ValueError, match="no patch border"):
        patch_border_ratio(smooth[:5, :5], 14)
