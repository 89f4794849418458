"""Can a stage-1 recipe's denoiser fit a few training samples? (docs/models.md, "What the denoiser fits").

    python3 docs/analysis/fit_subset.py --data data/cache/toy_1to1_train_render \
        --run data/runs/render_s1 --samples 32 --steps 800 --out data/evals/fit/velocity32.jsonl

Builds the run's model afresh (its configuration and seed, the standardiser calibrated as the run
calibrates it), trains it on ``--samples`` cached samples alone (evenly spaced through the
cache; batch 16, the run's AdamW at its constant peak learning rate, no EMA), and every
``--every`` steps scores the conditional mean, one Euler step from σ = 1 with a fixed noise, on
those samples and on as many others of the cache (each halfway between two of them): the mean
|log d̂ − log d| of the frozen head's depth against the head's depth of the true tokens (the
decoded-depth loss's residual, 0 for the true tokens). ``--sigma-one`` trains every sample at
σ = 1 (a pure regressor of the conditional mean; the flow term is then the clean-token MSE).
One JSON line per evaluation goes to ``--out`` (refused when it exists).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the feature cache to draw the samples from")
    parser.add_argument("--run", default="data/runs/render_s1", help="the run whose configuration to train")
    parser.add_argument("--samples", type=int, default=32, help="samples to fit (a multiple of 16)")
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--sigma-one", action="store_true", help="train every sample at sigma = 1")
    parser.add_argument("--out", required=True, help="a new .jsonl file")
    args = parser.parse_args()
    out = Path(args.out)
    if out.exists():
        sys.exit(f"{out}: exists; choose a new --out")
    if args.samples < 16 or args.samples % 16:
        sys.exit(f"--samples: a multiple of 16, got {args.samples}")

    import z3d.diffusion.objective as objective
    from z3d.model import relative_pose12
    from z3d.train.sampler import sample_generator
    from z3d.train.z3d_task import Z3DTask, Z3DTrainConfig, decoded_log_depth_residual
    from z3d.utils.config import load_config

    torch.set_num_threads(1)
    if args.sigma_one:
        objective.sample_training_sigmas = lambda batch_size, *, shift, config, generator, device=None: (
            torch.ones(batch_size, device=device)
        )
    config = load_config(Z3DTrainConfig, Path(args.run) / "run_config.json")
    config = replace(config, data=replace(config.data, features=args.data, val_features=None))
    task = Z3DTask(config, device="cpu")
    module = task.build_model()
    z3d = module.z3d
    dataset = task.train_dataset()
    stride = len(dataset) // (2 * args.samples)
    fit = [2 * stride * i for i in range(args.samples)]
    others = [2 * stride * i + stride for i in range(args.samples)]

    def batches(indices: list[int]) -> list:
        return [
            task.collate([(dataset[i], i) for i in indices[k : k + 16]]) for k in range(0, len(indices), 16)
        ]

    fit_batches, other_batches = batches(fit), batches(others)

    @torch.no_grad()
    def conditional_mean_residual(batch_list: list) -> float:
        errors = []
        for b in batch_list:
            taps = tuple(b.source_taps)
            pose12 = relative_pose12(
                b.cam_from_world_src0, b.cam_from_world_tgt, b.depth_scale
            )  # [B, S_tgt, 12]
            tgt_geo, src_geo = module._camera_geometry(b, taps, b.grid)
            tokens = z3d.sample(
                list(taps), pose12, grid=b.grid, num_steps=1, generator=torch.Generator().manual_seed(123),
                target_geometry=tgt_geo, source_geometry=src_geo,
            )  # fmt: skip
            residual = decoded_log_depth_residual(
                z3d, z3d.standardizer.normalize(tokens), b.target_tokens, grid=b.grid, sources=taps
            )  # [B, S_tgt, H, W]
            errors.append(residual.abs().mean(dim=(1, 2, 3)))
        return torch.cat(errors).mean().item()

    optim = config.train.optim
    params = [p for p in module.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=optim.lr, betas=optim.betas, weight_decay=optim.weight_decay)
    order = torch.Generator().manual_seed(config.train.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with out.open("x") as log:
        for step in range(args.steps + 1):
            if step % args.every == 0 or step == args.steps:
                module.eval()
                record = {
                    "step": step,
                    "fit": conditional_mean_residual(fit_batches),
                    "others": conditional_mean_residual(other_batches),
                    "minutes": round((time.time() - start) / 60, 2),
                }
                print(json.dumps(record), flush=True)
                log.write(json.dumps(record) + "\n")
                log.flush()
                module.train()
            if step == args.steps:
                break
            pick = torch.randperm(args.samples, generator=order)[:16].tolist()
            batch = task.collate([(dataset[fit[i]], fit[i]) for i in pick])
            loss = module(batch, [sample_generator(1000 + step, p) for p in batch.positions])
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, optim.grad_clip)
            optimizer.step()


if __name__ == "__main__":
    main()
