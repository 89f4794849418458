"""Z3D stage-1 training throughput on this CPU: samples/s of one optimiser step, variants in one run.

Builds the toy-world shapes (a random toy VGGT at 112², 8x8 patches, token dim 192; the toy
Z3D preset's DiT) and times a full optimiser step (forward, backward, AdamW, EMA) of a batch
of 1->1 samples for each variant, interleaved round by round so that a machine shared with
other jobs slows every variant alike:

* ``on_the_fly``: the 3DFM encodes the batch's images every step (training without a cache);
* ``cached``: tokens, cameras and source depth come from memory (``z3d features`` + ``--features``);
* ``cached_threads2``: the same with two torch threads;
* ``cached_compile``: the same with the denoiser under ``torch.compile`` (skipped with
  ``--no-compile``: compiling takes minutes on 2 cores).

It also measures a dense fp32 matmul of the DiT's shapes in the same run, prints the CPU and
its matmul-relevant flags, the ratios to ``on_the_fly`` and each variant's GFLOP/s as a share
of that matmul rate.

    python benchmarks/z3d_training.py                       # rays_prior, batch 16, 6 rounds
    python benchmarks/z3d_training.py --conditioning pose12 --no-compile --json out.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import torch

MATMUL_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "fma")


def cpu_info() -> dict:
    """The CPU's model name and its matmul-relevant flags (Linux /proc/cpuinfo)."""
    name, flags = platform.processor() or "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and name in ("unknown", "", "x86_64"):
                name = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return {"model": name, "flags": [f for f in MATMUL_FLAGS if f in flags], "cores": torch.get_num_threads()}


def matmul_gflops(n: int = 1024, k: int = 192, m: int = 768, *, min_time: float = 0.5) -> float:
    """fp32 GFLOP/s of ``[n, k] @ [k, m]`` (the DiT's MLP shape), at least ``min_time`` seconds."""
    a, b = torch.randn(n, k), torch.randn(k, m)
    a @ b
    rounds, start = 0, time.perf_counter()
    while True:
        a @ b
        rounds += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_time and rounds >= 3:
            return 2.0 * n * k * m * rounds / elapsed / 1e9


def build(conditioning: str, batch_size: int, seed: int = 0, depth_loss_weight: float = 0.0):
    """A random toy Z3D train module and one batch in both forms (images, cached tokens)."""
    from z3d.backbones.vggt import VGGT, vggt_toy_config
    from z3d.model import Z3DModel
    from z3d.train.z3d_task import Z3DBatch, Z3DTrainModule, z3d_toy_stage1

    torch.manual_seed(seed)
    backbone = VGGT(vggt_toy_config()).eval().requires_grad_(False)
    preset = z3d_toy_stage1(token_dim=backbone.token_dim, num_taps=len(backbone.tap_layers))
    dit = replace(preset.model.dit, camera_conditioning=conditioning)
    model = Z3DModel(replace(preset.model, dit=dit), backbone)
    B, H = batch_size, 112
    src = torch.rand(B, 1, 3, H, H)
    tgt = torch.rand(B, 1, 3, H, H)
    K = torch.tensor([[87.9, 0.0, 55.5], [0.0, 87.9, 55.5], [0.0, 0.0, 1.0]]).expand(B, 1, 3, 3).clone()
    cams_src = torch.eye(4).expand(B, 1, 4, 4).clone()
    cams_tgt = torch.eye(4).expand(B, 1, 4, 4).clone()
    cams_tgt[..., 0, 3] = 0.3
    common = dict(
        positions=tuple(range(B)), cam_from_world_src0=cams_src[:, 0], cam_from_world_tgt=cams_tgt,
        depth_scale=torch.full((B,), 2.0), cam_from_world_src=cams_src, K_src=K, K_tgt=K,
    )  # fmt: skip
    with torch.no_grad():
        from z3d.train.features import encode_features

        taps, tokens, grid = encode_features(backbone, src, tgt)
        depth = backbone.decode_depth(list(taps), grid=grid).depth.float()
    model.standardizer.calibrate([tokens])
    on_the_fly = Z3DBatch(**common, source_images=src, target_images=tgt)
    cached = Z3DBatch(**common, source_taps=taps, target_tokens=tokens, grid=grid, source_depth=depth)
    return Z3DTrainModule(model, depth_loss_weight=depth_loss_weight), on_the_fly, cached


def step_fn(module, batch, *, compile_denoiser: bool = False):
    """One optimiser step (forward, backward, AdamW, EMA) as a closure."""
    from z3d.train.ema import EMA
    from z3d.train.sampler import sample_generator

    if compile_denoiser:
        module.denoiser.forward = torch.compile(module.denoiser.forward)
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    ema = EMA(module, decay=0.998, warmup=True)

    def run() -> None:
        loss = module(batch, [sample_generator(0, p) for p in batch.positions])
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        ema.update(module)

    return run


def step_flops(module, batch) -> float:
    """FLOPs of one forward + backward (3x the forward's matmul FLOPs, counted by torch)."""
    from torch.utils.flop_counter import FlopCounterMode

    from z3d.train.sampler import sample_generator

    with FlopCounterMode(display=False) as counter:
        module(batch, [sample_generator(0, p) for p in batch.positions])
    return 3.0 * counter.get_total_flops()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--conditioning", default="rays_prior", choices=("pose12", "rays", "rays_prior", "rays_warp")
    )
    parser.add_argument(
        "--depth-loss-weight", type=float, default=0.0, help="the decoded-depth loss's weight"
    )
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    torch.set_num_threads(1)
    variants = {}
    setup = dict(depth_loss_weight=args.depth_loss_weight)
    module, on_the_fly, cached = build(args.conditioning, args.batch_size, **setup)
    flops = step_flops(module, cached)
    variants["on_the_fly"] = (step_fn(module, on_the_fly), 1)
    variants["cached"] = (step_fn(build(args.conditioning, args.batch_size, **setup)[0], cached), 1)
    variants["cached_threads2"] = (step_fn(build(args.conditioning, args.batch_size, **setup)[0], cached), 2)
    if not args.no_compile:
        variants["cached_compile"] = (
            step_fn(build(args.conditioning, args.batch_size, **setup)[0], cached, compile_denoiser=True),
            1,
        )
    times: dict[str, list[float]] = {name: [] for name in variants}
    rates = []
    for r in range(args.warmup + args.rounds):
        for name, (run, threads) in variants.items():
            torch.set_num_threads(threads)
            start = time.perf_counter()
            run()
            if r >= args.warmup:
                times[name].append(time.perf_counter() - start)
        torch.set_num_threads(1)
        rates.append(matmul_gflops())
    matmul = sorted(rates)[len(rates) // 2]
    base = sorted(times["on_the_fly"])[len(times["on_the_fly"]) // 2]
    report = {
        "cpu": cpu_info(), "conditioning": args.conditioning, "batch_size": args.batch_size,
        "depth_loss_weight": args.depth_loss_weight,
        "matmul_fp32_gflops_1thread": matmul, "denoiser_step_gflop": flops / 1e9, "variants": {},
    }  # fmt: skip
    print(f"CPU: {report['cpu']['model']}  flags: {' '.join(report['cpu']['flags'])}")
    print(
        f"fp32 matmul (1 thread, DiT MLP shape): {matmul:.1f} GFLOP/s; denoiser step {flops / 1e9:.1f} GFLOP"
    )
    print(
        f"{'variant':<18} {'s/step':>8} {'samples/s':>10} {'x on_the_fly':>13} {'GFLOP/s':>9} {'% matmul':>9}"
    )
    for name, ts in times.items():
        med = sorted(ts)[len(ts) // 2]
        gflops = flops / med / 1e9
        threads = variants[name][1]
        row = {
            "s_per_step": med, "samples_per_s": args.batch_size / med, "speedup": base / med,
            "denoiser_gflops": gflops, "matmul_share": gflops / (matmul * threads), "threads": threads,
        }  # fmt: skip
        report["variants"][name] = row
        print(
            f"{name:<18} {med:>8.3f} {row['samples_per_s']:>10.1f} {row['speedup']:>13.2f} "
            f"{gflops:>9.1f} {100 * row['matmul_share']:>8.0f}%"
        )
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
