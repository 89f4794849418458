"""benchmarks/sampling.py: its analytic FLOP count is exact, and the script runs."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from z3d.diffusion.dit import DiT, dit_tiny

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "sampling.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("z3d_bench_sampling", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def _counted_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


@pytest.mark.parametrize("cross_attn_modulation", ["none", "adaln_zero"])
def test_analytic_linear_flops_match_the_flop_counter(bench, cross_attn_modulation: str) -> None:
    config = dataclasses.replace(dit_tiny(32, tap_dim=24), cross_attn_modulation=cross_attn_modulation)
    model = DiT(config)
    batch, num_tgt, grid, num_src, source_grid = 2, 3, (2, 5), 2, (3, 3)
    x_t = torch.randn(batch, num_tgt, 10, 32)
    t, pose12 = torch.rand(batch), torch.randn(batch, num_tgt, 12)
    sources = [torch.randn(batch, num_src, 9, 24) for _ in range(4)]
    flops = bench.analytic_flops(
        config, batch=batch, num_targets=num_tgt, num_tokens=10, num_sources=num_src, num_source_tokens=9
    )
    # torch's counter has no formula for the CPU flash-attention kernel, so compare the matmuls.
    uncached = _counted_flops(
        lambda: model(x_t, t, pose12, grid=grid, sources=sources, source_grid=source_grid)
    )
    assert uncached == flops.step_linear + flops.context
    cache = model.precompute_context(sources, source_grid=source_grid)
    assert _counted_flops(lambda: model.precompute_context(sources, source_grid=source_grid)) == flops.context
    assert _counted_flops(lambda: model(x_t, t, pose12, grid=grid, context=cache)) == flops.step_linear
    assert flops.step_attention == 2 * 4 * batch * 30**2 * 32 + 3 * 4 * batch * 30 * 72 * 32


def test_benchmark_runs(bench, capsys) -> None:
    rows = bench.main(["--cases", "tiny", "--dtypes", "fp32", "--tiny-steps", "2", "--matmul-seconds", "0.2"])
    assert [r["cache"] for r in rows] == [True, False]
    for row in rows:
        assert row["per_step_s"] > 0 and row["achieved_gflops"] > 0 and row["matmul_gflops"] > 0
    assert rows[0]["gflop_per_step"] < rows[1]["gflop_per_step"]  # the cache removes the K/V work
    assert "cache speed-up" in capsys.readouterr().out


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_matmul_probe_never_returns_zero(bench, dtype) -> None:
    # bf16 on a CPU without native bf16 was once timed with a kernel ~100x slower than the
    # model's and printed as 0 GFLOP/s: the probe must always report a positive, finite rate.
    for size, seconds in ((8, 0.0), (256, 0.05)):
        rate = bench.dense_matmul_gflops(dtype, torch.device("cpu"), size=size, seconds=seconds)
        assert 0 < rate < float("inf")


def test_auto_dtypes_follow_bf16_support(bench, monkeypatch) -> None:
    monkeypatch.setattr(bench, "bf16_supported", lambda device: False)
    assert bench._resolve_dtypes("auto", torch.device("cpu")) == ["fp32"]
    monkeypatch.setattr(bench, "bf16_supported", lambda device: True)
    assert bench._resolve_dtypes("auto", torch.device("cpu")) == ["fp32", "bf16"]
    assert bench._resolve_dtypes("bf16", torch.device("cpu")) == ["bf16"]  # asked for: run (with a note)
    with pytest.raises(SystemExit, match="fp16"):
        bench._resolve_dtypes("fp16", torch.device("cpu"))
    model, flags = bench.cpu_description()
    assert model and set(flags) == set(bench.MATMUL_FLAGS)
