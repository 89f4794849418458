"""Sampling speed of the Z3D denoiser, with and without the cross-attention cache.

For a tiny config and a VGGT-1B-shaped config (width 2048, 37x37 patch grid, 4 source taps)
with reduced depth, prints the sampling time per target view with the cache (source
keys/values projected once per sample) and without it (projected in every step), in fp32
and (where the device has fast bf16, or when asked) bf16 autocast, the achieved GFLOP/s from
an analytic FLOP count of the forward pass, and the dense-matmul GFLOP/s of the same dtype
measured in the same run (what the machine can do). It prints the CPU model and its
matmul-relevant flags; on a CPU without AMX-BF16 / AVX512-BF16 bf16 is emulated (several
times slower than fp32), so ``--dtypes auto`` (the default) leaves it out there.

On a CPU the VGGT-shaped case has 1 block and runs 2 steps; its 50-step and full-depth
(12-block) numbers are extrapolations from the measured per-step time, labelled as such. On
a GPU the VGGT-shaped cases (1 -> 1 and 2 -> 4) run the full 12 blocks for 50 steps.
Cached and uncached runs are interleaved and the fastest of a few is kept (one run each for
the CPU VGGT case); on a shared machine compare the achieved GFLOP/s with the matmul
GFLOP/s measured between the same runs.

    python benchmarks/sampling.py                  # CPU: tiny + VGGT-shaped 1 block, fp32 (+ bf16 if fast)
    python benchmarks/sampling.py --device cuda    # GPU: full depth, 50 steps, flash attention in bf16
    python benchmarks/sampling.py --cases tiny --dtypes fp32 --json out.json
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.nn import functional as F

from z3d.diffusion.dit import DiT, DiTConfig, dit_tiny, dit_vggt_1b
from z3d.diffusion.sampling import sample_tokens
from z3d.diffusion.schedules import FlowMatchingConfig
from z3d.utils.runtime import bf16_supported, cpu_flags

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


@dataclass(frozen=True, kw_only=True)
class Case:
    """One benchmark shape: a denoiser config and a sampling problem."""

    name: str
    config: DiTConfig
    num_sources: int
    num_targets: int
    grid: tuple[int, int]
    num_steps: int
    full_depth: int  # depth the per-step time is extrapolated to
    repeats: int = 1  # timed runs; the fastest is reported


@dataclass(frozen=True, kw_only=True)
class Flops:
    """Analytic FLOPs (multiply-add = 2) of one forward pass, split by what the cache saves."""

    step_linear: float  # per step, cached: every matmul except the source/context projections
    step_attention: float  # per step: QK^T and AV of self- and cross-attention
    context: float  # source embedding + per-layer K/V projections (once with the cache)

    @property
    def step_cached(self) -> float:
        return self.step_linear + self.step_attention

    @property
    def step_uncached(self) -> float:
        return self.step_cached + self.context


def analytic_flops(
    config: DiTConfig,
    *,
    batch: int,
    num_targets: int,
    num_tokens: int,
    num_sources: int,
    num_source_tokens: int,
) -> Flops:
    """Count the matmul FLOPs of ``DiT.forward`` (element-wise ops are ignored)."""
    width, hidden = config.width, int(config.width * config.mlp_ratio)
    n = batch * num_targets * num_tokens  # target tokens in the batch
    m = config.num_taps * num_sources * num_source_tokens  # context tokens per sample
    views = batch * num_targets
    mod_ca = 3 if config.cross_attn_modulation == "adaln_zero" else 0
    linear = 2 * n * config.in_dim * width  # x_embed
    linear += 2 * batch * (config.frequency_embedding_size * width + width * width)  # timestep MLP
    linear += 2 * views * (config.pose_encoder.feature_dim * width + width * width)  # pose MLP
    cross = 2 * n * width * width * 2  # cross-attention q and output projections
    mlp = 2 * n * width * hidden * 2
    block = 2 * n * width * 3 * width + 2 * n * width * width + cross + mlp  # qkv, proj, cross, MLP
    block += 2 * views * width * (6 + mod_ca) * width  # adaLN
    final = cross + mlp + 2 * n * width * config.in_dim + 2 * views * width * (5 + mod_ca) * width
    linear += config.depth * block + final
    attention = config.depth * 4 * batch * (num_targets * num_tokens) ** 2 * width  # self: QK^T + AV
    attention += (config.depth + 1) * 4 * n * m * width  # cross
    context = 2 * batch * m * config.source_dim * width  # per-tap source projections
    context += (config.depth + 1) * 2 * batch * m * width * 2 * width  # K/V of every layer
    return Flops(step_linear=float(linear), step_attention=float(attention), context=float(context))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device, dtype: torch.dtype):
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


MIN_MATMUL_ROUNDS = 3


def dense_matmul_gflops(
    dtype: torch.dtype,
    device: torch.device,
    *,
    size: int,
    seconds: float = 1.0,
    min_rounds: int = MIN_MATMUL_ROUNDS,
) -> float:
    """GFLOP/s of a square ``size x size`` ``F.linear`` in ``dtype``: the machine's practical peak.

    ``F.linear`` is the kernel every ``nn.Linear`` of the denoiser runs (on a CPU, oneDNN for
    bf16); a bare ``a @ b`` in bf16 takes a reference kernel on CPUs without native bf16 that
    is ~10x slower still, which is how this probe once reported 0 GFLOP/s. The timed loop runs
    at least ``min_rounds`` rounds and at least ``seconds`` (``perf_counter``), so one slow or
    descheduled round never decides the rate, and the result is never 0.
    """
    a = torch.randn(size, size, device=device).to(dtype)
    weight = torch.randn(size, size, device=device).to(dtype)
    F.linear(a, weight)  # warm-up: kernel selection, allocator
    _sync(device)
    reps, start = 0, time.perf_counter()
    while reps < min_rounds or time.perf_counter() - start < seconds:
        for _ in range(10 if device.type == "cuda" else 1):  # keep a GPU queue busy between syncs
            F.linear(a, weight)
            reps += 1
        _sync(device)
    elapsed = max(time.perf_counter() - start, 1e-9)
    return 2 * size**3 * reps / elapsed / 1e9


MATMUL_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_description() -> tuple[str, dict[str, bool]]:
    """The CPU model and whether it has each matmul-relevant flag (from ``/proc/cpuinfo``)."""
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    flags = cpu_flags()
    return model, {flag: flag in flags for flag in MATMUL_FLAGS}


def _problem(case: Case, device: torch.device) -> dict:
    h, w = case.grid
    gen = torch.Generator(device=device).manual_seed(0)
    sources = [
        torch.randn(1, case.num_sources, h * w, case.config.source_dim, generator=gen, device=device)
        for _ in range(case.config.num_taps)
    ]
    pose12 = torch.randn(1, case.num_targets, 12, generator=gen, device=device)
    return dict(sources=sources, pose12=pose12, grid=case.grid, config=FlowMatchingConfig(), generator=gen)


def warm_up(case: Case, model: DiT, dtype: torch.dtype, *, device: torch.device) -> None:
    """One uncached step: loads diffusers, creates the kernels and fills the allocator."""
    with torch.no_grad(), _autocast(device, dtype):
        sample_tokens(model, **_problem(case, device), num_steps=1, use_cache=False)
    _sync(device)


def time_sampling(
    case: Case, model: DiT, dtype: torch.dtype, *, use_cache: bool, device: torch.device
) -> dict:
    """Time one sampling run of ``case.num_steps`` steps, and the cache's precompute inside it.

    The precompute is timed where the sampler calls it (``model.precompute_context`` wrapped for
    the run), so the steps' time, total minus precompute, comes from one run and stays positive
    however loaded the machine is.
    """
    problem = _problem(case, device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    precompute = [0.0]
    original = model.precompute_context

    def timed_precompute(*args, **kwargs):
        _sync(device)
        start = time.perf_counter()
        out = original(*args, **kwargs)
        _sync(device)
        precompute[0] += time.perf_counter() - start
        return out

    model.precompute_context = timed_precompute  # an instance attribute shadows the method
    try:
        with torch.no_grad(), _autocast(device, dtype):
            start = time.perf_counter()
            sample_tokens(model, **problem, num_steps=case.num_steps, use_cache=use_cache)
            _sync(device)
            total = time.perf_counter() - start
    finally:
        del model.precompute_context
    result = {"total_s": total, "precompute_s": precompute[0]}
    if device.type == "cuda":
        result["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return result


def _fastest(
    case: Case,
    model: DiT,
    dtype: torch.dtype,
    *,
    device: torch.device,
    matmul_size: int,
    matmul_seconds: float,
) -> tuple[dict[bool, dict], float]:
    """Cached and uncached runs interleaved ``case.repeats`` times, each with a matmul measurement.

    Keeps the fastest run of each kind and the fastest matmul: on a shared machine these are
    the least disturbed, and interleaving exposes both kinds to the same load.
    """
    best: dict[bool, dict] = {}
    matmul = 0.0
    for _ in range(case.repeats):
        seconds = matmul_seconds / case.repeats
        matmul = max(matmul, dense_matmul_gflops(dtype, device, size=matmul_size, seconds=seconds))
        for use_cache in (True, False):
            timing = time_sampling(case, model, dtype, use_cache=use_cache, device=device)
            if use_cache not in best or timing["total_s"] < best[use_cache]["total_s"]:
                best[use_cache] = timing
    for timing in best.values():
        timing["per_step_s"] = (timing["total_s"] - timing["precompute_s"]) / case.num_steps
    return best, matmul


def default_cases(device: torch.device, *, vggt_depth: int | None, vggt_steps: int | None) -> dict[str, Case]:
    """``tiny``, ``vggt1b`` (1 -> 1) and ``vggt1b_2to4``; on a GPU the VGGT cases run at full depth."""
    on_gpu = device.type == "cuda"
    depth = vggt_depth or (12 if on_gpu else 1)
    tiny = dataclasses.replace(dit_tiny(64, depth=2, num_heads=4), tap_dim=64)
    vggt = dataclasses.replace(dit_vggt_1b(), depth=depth)
    vggt_case = dict(
        config=vggt, grid=(37, 37), num_steps=vggt_steps or (50 if on_gpu else 2), full_depth=12,
        repeats=3 if on_gpu else 1,
    )  # fmt: skip
    return {
        "tiny": Case(
            name="tiny 2->4",
            config=tiny,
            num_sources=2,
            num_targets=4,
            grid=(6, 8),
            num_steps=50,
            full_depth=2,
            repeats=3,
        ),  # fmt: skip
        "vggt1b": Case(name=f"VGGT-1B-shaped 1->1, {depth} blk", num_sources=1, num_targets=1, **vggt_case),
        "vggt1b_2to4": Case(
            name=f"VGGT-1B-shaped 2->4, {depth} blk", num_sources=2, num_targets=4, **vggt_case
        ),
    }


def run_case(
    case: Case, dtypes: list[str], device: torch.device, *, matmul_size: int, matmul_seconds: float
) -> list[dict]:
    model = DiT(case.config).to(device).eval()
    h, w = case.grid
    flops = analytic_flops(
        case.config, batch=1, num_targets=case.num_targets, num_tokens=h * w,
        num_sources=case.num_sources, num_source_tokens=h * w,
    )  # fmt: skip
    full = analytic_flops(
        dataclasses.replace(case.config, depth=case.full_depth), batch=1, num_targets=case.num_targets,
        num_tokens=h * w, num_sources=case.num_sources, num_source_tokens=h * w,
    )  # fmt: skip
    rows = []
    for dtype_name in dtypes:
        warm_up(case, model, DTYPES[dtype_name], device=device)
        timings, matmul = _fastest(
            case,
            model,
            DTYPES[dtype_name],
            device=device,
            matmul_size=matmul_size,
            matmul_seconds=matmul_seconds,
        )
        for use_cache, timing in timings.items():
            steps = case.num_steps
            executed = flops.context + steps * flops.step_cached if use_cache else steps * flops.step_uncached
            step_flops = flops.step_cached if use_cache else flops.step_uncached
            # 50 steps at the measured per-step rate; full depth scaled by the FLOP ratio.
            t50 = timing["precompute_s"] + 50 * timing["per_step_s"]
            scale = (full.step_cached if use_cache else full.step_uncached) / step_flops
            t50_full = (
                timing["precompute_s"] * full.context / flops.context + 50 * timing["per_step_s"] * scale
            )
            rows.append({
                "case": case.name, "dtype": dtype_name, "cache": use_cache, "steps_run": steps,
                "per_step_s": timing["per_step_s"], "precompute_s": timing["precompute_s"],
                "total_s": timing["total_s"],
                "s_per_target_view_measured": timing["total_s"] / case.num_targets,
                "s_per_target_view_50_steps": t50 / case.num_targets,
                "s_per_target_view_50_steps_full_depth": t50_full / case.num_targets,
                "achieved_gflops": executed / timing["total_s"] / 1e9,
                "matmul_gflops": matmul, "matmul_size": matmul_size,
                "gflop_per_step": step_flops / 1e9,
                **({"peak_memory_gib": timing["peak_memory_gib"]} if "peak_memory_gib" in timing else {}),
            })  # fmt: skip
    del model
    return rows


def print_rows(rows: list[dict]) -> None:
    header = (
        f"{'case':<34} {'dtype':<5} {'cache':<5} {'steps':>5} {'s/step':>8} {'GFLOP/step':>10} "
        f"{'GFLOP/s':>8} {'matmul':>8} {'%peak':>6} {'s/view(run)':>11} {'s/view@50':>10} {'@50,full':>9}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['case']:<34} {r['dtype']:<5} {'on' if r['cache'] else 'off':<5} {r['steps_run']:>5} "
            f"{r['per_step_s']:>8.3f} {r['gflop_per_step']:>10.1f} {r['achieved_gflops']:>8.1f} "
            f"{r['matmul_gflops']:>8.1f} {100 * r['achieved_gflops'] / r['matmul_gflops']:>5.0f}% "
            f"{r['s_per_target_view_measured']:>11.2f} {r['s_per_target_view_50_steps']:>10.2f} "
            f"{r['s_per_target_view_50_steps_full_depth']:>9.1f}"
        )
    by_key = {(r["case"], r["dtype"], r["cache"]): r for r in rows}
    print()
    for (case, dtype, cache), r in by_key.items():
        if cache and (case, dtype, False) in by_key:
            off = by_key[(case, dtype, False)]
            if min(r["per_step_s"], r["s_per_target_view_50_steps"]) <= 0.0:
                print(f"cache speed-up  {case} {dtype}: not measured (its steps took no measurable time)")
                continue
            print(
                f"cache speed-up  {case} {dtype}: per step x{off['per_step_s'] / r['per_step_s']:.2f}, "
                f"50-step sampling x{off['s_per_target_view_50_steps'] / r['s_per_target_view_50_steps']:.2f}"
            )


def _resolve_dtypes(text: str, device: torch.device) -> list[str]:
    """``auto``: fp32, plus bf16 where it is fast; else the listed dtypes, checked."""
    if text.strip() == "auto":
        return ["fp32", "bf16"] if bf16_supported(device) else ["fp32"]
    dtypes = [d.strip() for d in text.split(",") if d.strip()]
    unknown = sorted(set(dtypes) - set(DTYPES))
    if unknown or not dtypes:
        raise SystemExit(f"--dtypes: unknown {unknown or text!r}; choose from auto or {sorted(DTYPES)}")
    return dtypes


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--cases", default=None, help="comma list of: tiny, vggt1b, vggt1b_2to4")
    parser.add_argument(
        "--dtypes",
        default="auto",
        help="comma list of fp32, bf16; auto: fp32, plus bf16 where it is fast (AMX / AVX512-BF16, CUDA)",
    )
    parser.add_argument("--vggt-depth", type=int, default=None, help="VGGT-shaped blocks (1 CPU, 12 GPU)")
    parser.add_argument(
        "--vggt-steps", type=int, default=None, help="steps run (default: 2 on CPU, 50 on GPU)"
    )
    parser.add_argument(
        "--tiny-steps", type=int, default=None, help="steps run for the tiny case (default 50)"
    )
    parser.add_argument(
        "--matmul-size", type=int, default=None, help="dense matmul size (2048 CPU, 8192 GPU)"
    )
    parser.add_argument("--matmul-seconds", type=float, default=1.0, help="how long to time the dense matmul")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device is available")
        torch.backends.cuda.matmul.allow_tf32 = False  # fp32 means fp32 here
    dtypes = _resolve_dtypes(args.dtypes, device)
    cases = default_cases(device, vggt_depth=args.vggt_depth, vggt_steps=args.vggt_steps)
    if args.tiny_steps:
        cases["tiny"] = dataclasses.replace(cases["tiny"], num_steps=args.tiny_steps)
    default_names = "tiny,vggt1b,vggt1b_2to4" if device.type == "cuda" else "tiny,vggt1b"
    names = [c.strip() for c in (args.cases or default_names).split(",") if c.strip()]
    if sorted(set(names) - set(cases)):
        raise SystemExit(f"--cases: unknown {sorted(set(names) - set(cases))}; choose from {sorted(cases)}")
    size = args.matmul_size or (8192 if device.type == "cuda" else 2048)
    if device.type == "cuda":
        device_name, flags = torch.cuda.get_device_name(device), {}
    else:
        model, flags = cpu_description()
        device_name = f"{model} x{torch.get_num_threads()} threads"
    print(f"device: {device_name}, torch {torch.__version__}")
    if flags:
        print("cpu flags: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in flags.items()))
    fast_bf16 = bf16_supported(device)
    print(
        f"bf16 fast here (precision='auto' picks it): {'yes' if fast_bf16 else 'no, fp32 is the fast dtype'}"
    )
    if "bf16" in dtypes and not fast_bf16:
        print(
            "note: bf16 was asked for on a device without native bf16 matmuls; it is emulated and slow here"
        )
    rows = []
    for name in names:
        rows += run_case(cases[name], dtypes, device, matmul_size=size, matmul_seconds=args.matmul_seconds)
    print()
    print_rows(rows)
    print(
        f"\nmatmul: dense {size}x{size} F.linear GFLOP/s of the same dtype (the denoiser's kernel), measured"
        " between the case's runs, >= 3 rounds and >= --matmul-seconds; %peak = GFLOP/s / matmul."
        "\ns/view(run): measured for the steps run; s/view@50: precompute + 50 x measured per-step time;"
        "\n@50,full: the same scaled by the analytic FLOPs of the full-depth model (an extrapolation)."
    )
    if args.json:
        with open(args.json, "w") as f:
            payload = {"device": device_name, "cpu_flags": flags, "torch": torch.__version__, "rows": rows}
            json.dump(payload, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
