"""benchmarks/gpu_check.py: its dry run (the full check's code path at toy size on the CPU) runs every
section without error and reports the fields the GPU run will fill; guards, budget, OOM halving, the
FLOP counter and the device runner."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from z3d.diffusion.dit import DiT, dit_tiny

ROOT = Path(__file__).resolve().parents[2]
SECTIONS = ["build", "encode_decode", "sampling", "numerics", "train_stage1", "train_stage2"]

pytestmark = pytest.mark.usefixtures("one_thread")


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def gpu_check():
    yield _load("z3d_gpu_check", ROOT / "benchmarks" / "gpu_check.py")
    del sys.modules["z3d_gpu_check"]


@pytest.fixture(scope="module")
def dry_run(gpu_check, tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check") / "report.json"
    report = gpu_check.main(["--dry-run", "--out", str(out), "--no-json"])
    return report, out


def test_dry_run_runs_every_section(dry_run, capsys) -> None:
    report, out = dry_run
    assert report["schema"] == "z3d-gpu-check/1" and report["mode"] == "dry_run"
    assert list(report["sections"]) == SECTIONS
    for name, entry in report["sections"].items():
        assert entry["status"] == "ok", (name, entry.get("error"), entry.get("traceback"))
        assert entry["seconds"] >= 0 and entry["result"]
    # the file is the report
    assert json.loads(out.read_text()) == json.loads(json.dumps(report, default=str))
    env = report["environment"]
    assert env["device_type"] == "cpu" and env["torch"] == torch.__version__
    assert report["peak_bf16_tflops"] is None  # no GPU: no peak, no MFU


def test_dry_run_build_and_inference_sections(dry_run) -> None:
    sections = {name: entry["result"] for name, entry in dry_run[0]["sections"].items()}
    build = sections["build"]
    for part in ("backbone", "denoiser"):
        assert build[part]["matches_meta"] and build[part]["params"] > 0
        assert build[part]["readme_params"] is None  # toy sizes: no README figure to compare
    for stage in ("stage1", "stage2"):
        flops = build["train_flops_per_sample"][stage]
        assert flops["backbone_forward"] > 0 and flops["denoiser_forward"] > 0
    assert build["weights_gb"] > 0
    enc = sections["encode_decode"]
    assert enc["images"] == [1, 2, 3, 28, 28] and enc["depth"] == [1, 2, 28, 28] and enc["depth_is_finite"]
    assert enc["encode_s"] > 0 and enc["decode_s"] > 0
    rows = sections["sampling"]["rows"]
    assert {(r["setting"], r["steps"], r["cache"]) for r in rows} == {
        (setting, steps, cache) for setting in ("1to1", "2to4") for steps in (8, 2) for cache in (True, False)
    }
    assert sections["sampling"]["matmul_gflops"] > 0
    for r in rows:
        assert r["s_per_target_view"] > 0 and r["gflops"] > 0 and r["fraction_of_matmul"] > 0
    by_key = {(r["setting"], r["steps"], r["cache"]): r for r in rows}
    cached, uncached = by_key[("2to4", 8, True)], by_key[("2to4", 8, False)]
    assert cached["gflop"] < uncached["gflop"]  # the cache saves the K/V work
    num = sections["numerics"]
    for mode in ("bf16_autocast", "bf16_weights"):
        assert num[mode]["is_finite"] and 0 < num[mode]["rel_l2"] < num["tolerance_rel_l2"]
    assert num["within_tolerance"]


def test_dry_run_training_sections(dry_run) -> None:
    sections = dry_run[0]["sections"]
    for stage in (1, 2):
        r = sections[f"train_stage{stage}"]["result"]
        assert r["stage"] == stage and r["batch_size"] == r["preset_batch_size"]
        assert r["attempts"] == [{"batch_size": r["batch_size"], "error": None}]
        assert r["steps"] == 2 and r["timed_steps"] == 1 and r["losses_finite"]
        assert r["s_per_step"] > 0 and r["samples_per_s"] > 0 and r["model_tflops_per_s"] > 0
        assert r["mfu"] is None and r["peak_gb"] is None  # CPU: no peak table entry, no CUDA memory stats


def test_table_names_every_section(gpu_check, dry_run) -> None:
    table = gpu_check.format_table(dry_run[0])
    for name in SECTIONS:
        assert name in table
    assert "s/view" in table and "s/step" in table


def test_a_failing_section_is_recorded_and_the_next_runs(gpu_check, monkeypatch) -> None:
    def broken(check):
        raise RuntimeError("planted failure")

    monkeypatch.setitem(gpu_check.SECTIONS, "encode_decode", broken)
    report = gpu_check.run_check(
        gpu_check.DRY_RUN, torch.device("cpu"), budget_s=300, sections=["build", "encode_decode", "numerics"]
    )
    status = {name: entry["status"] for name, entry in report["sections"].items()}
    assert status == {"build": "ok", "encode_decode": "error", "numerics": "ok"}
    assert report["sections"]["encode_decode"]["error"] == "RuntimeError: planted failure"


def test_budget_and_missing_build_skip_sections(gpu_check) -> None:
    spent = gpu_check.run_check(
        gpu_check.DRY_RUN, torch.device("cpu"), budget_s=0, sections=["build", "numerics"]
    )
    for entry in spent["sections"].values():
        assert entry["status"] == "skipped" and "time budget" in entry["note"]
    unbuilt = gpu_check.run_check(gpu_check.DRY_RUN, torch.device("cpu"), budget_s=300, sections=["numerics"])
    assert unbuilt["sections"]["numerics"] == {"status": "skipped", "note": "needs the build section"}


def test_run_halving_halves_on_oom_only(gpu_check) -> None:
    def run(batch_size: int) -> dict:
        if batch_size > 4:
            raise torch.OutOfMemoryError(f"CUDA out of memory at batch {batch_size}")
        return {"s_per_step": 1.0}

    result = gpu_check.run_halving(run, 16, can_retry=lambda: True)
    assert result["batch_size"] == 4 and result["s_per_step"] == 1.0
    assert [a["batch_size"] for a in result["attempts"]] == [16, 8, 4]
    assert [a["error"] is None for a in result["attempts"]] == [False, False, True]
    with pytest.raises(torch.OutOfMemoryError):  # no time for another try
        gpu_check.run_halving(run, 16, can_retry=lambda: False)
    with pytest.raises(ValueError):  # not an OOM: raised at once

        def bad(batch_size: int) -> dict:
            raise ValueError("not memory")

        gpu_check.run_halving(bad, 16, can_retry=lambda: True)


def test_peak_table(gpu_check) -> None:
    assert gpu_check.peak_bf16_tflops("NVIDIA H100 80GB HBM3") == 989.0  # the SXM part
    assert gpu_check.peak_bf16_tflops("NVIDIA H100 PCIe") == 756.0
    assert gpu_check.peak_bf16_tflops("NVIDIA H200") == 989.0
    assert gpu_check.peak_bf16_tflops("NVIDIA A100-SXM4-80GB") == 312.0
    assert gpu_check.peak_bf16_tflops("NVIDIA GeForce RTX 4090") is None


def test_flop_counter_matches_the_analytic_count(gpu_check) -> None:
    """On a CPU attention runs the counted math path, so the count is benchmarks/sampling.py's, exactly."""
    sampling = _load("z3d_gpu_check_test_sampling", ROOT / "benchmarks" / "sampling.py")
    config = dataclasses.replace(dit_tiny(32, tap_dim=24))
    model = DiT(config)
    batch, num_tgt, grid, num_src, source_grid = 2, 3, (2, 5), 2, (3, 3)
    x_t, t, pose12 = torch.randn(batch, num_tgt, 10, 32), torch.rand(batch), torch.randn(batch, num_tgt, 12)
    sources = [torch.randn(batch, num_src, 9, 24) for _ in range(4)]
    counted = gpu_check.count_flops(
        lambda: model(x_t, t, pose12, grid=grid, sources=sources, source_grid=source_grid),
        torch.device("cpu"),
    )
    flops = sampling.analytic_flops(
        config, batch=batch, num_targets=num_tgt, num_tokens=10, num_sources=num_src, num_source_tokens=9
    )
    assert counted == flops.step_uncached
    del sys.modules["z3d_gpu_check_test_sampling"]


def test_synthetic_samples_follow_the_schema(gpu_check) -> None:
    data = gpu_check.SyntheticSamples(num_sources=2, num_targets=4, resolution=14, pool=2)
    sample = data[5]
    assert sample.validate() is sample
    assert sample.sources.images.shape == (2, 3, 14, 14) and sample.targets.depth.shape == (4, 14, 14)
    rot = sample.targets.cam_from_world[:, :3, :3]
    assert torch.allclose(rot @ rot.transpose(-1, -2), torch.eye(3).expand(4, 3, 3), atol=1e-5)


def test_full_size_presets_match_the_readme_on_meta(gpu_check) -> None:
    """What ``build`` and the training sections will check at full size, without allocating it."""
    from z3d.backbones.vggt import VGGT
    from z3d.train.z3d_task import Z3D_PRESETS

    readme = gpu_check.README
    with torch.device("meta"):
        backbone = VGGT(gpu_check.FULL.backbone())
    assert sum(p.numel() for p in backbone.parameters()) == readme["backbone_params"]
    for stage, batch in ((1, 16), (2, 4)):
        preset = Z3D_PRESETS["vggt1b"][stage](token_dim=backbone.token_dim, num_taps=len(backbone.tap_layers))
        assert preset.train.batch_size == batch and preset.model.dit.activation_checkpointing
        with torch.device("meta"):
            params = sum(p.numel() for p in DiT(preset.model.dit).parameters())
        assert abs(params - readme["denoiser_params"]) <= 0.02 * readme["denoiser_params"]
        config = gpu_check.check_train_config(preset, gpu_check.FULL, batch)
        assert config.effective_batch is None and config.train.grad_accum == 1
        assert config.train.steps == gpu_check.FULL.steps and config.train.mixed_precision == "bf16"
        assert config.data.resolution == (518, 518) and config.model.dit == preset.model.dit
        assert (config.train.val_every, config.train.ckpt_every, config.train.num_workers) == (0, 0, 0)


def test_device_runner_dry_run(tmp_path) -> None:
    """benchmarks/gpu_check.sh end to end on the CPU: the report lands in the given directory."""
    env = {**os.environ, "GPU_CHECK_ARGS": "--dry-run --sections build,numerics", "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), str(tmp_path)],
        env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert {name: e["status"] for name, e in report["sections"].items()} == {"build": "ok", "numerics": "ok"}
    assert (tmp_path / "gpu_check.log").is_file() and "numerics" in run.stdout
