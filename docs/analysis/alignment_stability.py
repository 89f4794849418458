"""How far a sample's AbsRel moves when its depth moves by float rounding (docs/evaluation.md, the IRLS floor).

    python3 docs/analysis/alignment_stability.py --data data/toy112 --split test \
        [--checkpoint toy] [--protocol 1to1] [--samples 24] [--perturbation 1e-7]

For the first `--samples` samples of the split (`z3d eval`'s order and noise seeds, one Euler
step: the shipped Z3D's conditional mean), the model's depth is scored as `z3d eval` scores it
(`score_prediction`, the true GT) and again after multiplying it by `1 + perturbation · N(0, 1)`
per pixel, under four per-view alignments: IRLS with 10 or 50 iterations and a residual floor of
1e-6 or 1e-3 times the GT's median depth (the default is 10 and 1e-6). Prints, per alignment, the
mean AbsRel and the mean and largest |change| of a sample's AbsRel.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch

from z3d.eval.loading import build_methods, method_sources
from z3d.eval.metrics.alignment import AlignmentConfig
from z3d.eval.runner import EvalConfig, iter_samples, sample_id, sample_seed, score_prediction
from z3d.model import source_depth_scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default="toy")
    parser.add_argument("--protocol", default="1to1")
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--perturbation", type=float, default=1e-7)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    base = EvalConfig(protocol=args.protocol, split=args.split, max_per_scene=2)
    method = build_methods(
        method_sources(args.checkpoint, protocol=args.protocol), names=("Z3D",), num_steps=1
    )[0][0]
    configs = {
        f"irls iters={iters} eps_rel={eps:g}": dataclasses.replace(
            base, alignment=AlignmentConfig(num_iters=iters, eps_rel=eps)
        )
        for iters, eps in ((10, 1e-6), (10, 1e-3), (50, 1e-6), (50, 1e-3))
    }
    scores: dict[str, list[tuple[float, float]]] = {name: [] for name in configs}
    for index, (_, sample) in enumerate(iter_samples(args.data, base)):
        if index >= args.samples:
            break
        src, tgt = sample.sources, sample.targets
        scale = float(source_depth_scale(src.depth[None], src.valid[None])[0])
        depth = method.predict(sample, scale=scale, seed=sample_seed(base.seed, sample_id(sample.meta))).depth
        noise = torch.randn(depth.shape, generator=torch.Generator().manual_seed(index))
        moved = depth * (1.0 + args.perturbation * noise)  # [S_tgt, H, W]
        for name, config in configs.items():
            a, b = (
                score_prediction(d, tgt.depth, tgt.valid, tgt.K, tgt.cam_from_world, config=config)[0][
                    "abs_rel"
                ]
                for d in (depth, moved)
            )
            scores[name].append((a, abs(a - b)))
    for name, rows in scores.items():
        values, changes = np.array(rows).T
        print(json.dumps({
            "alignment": name, "samples": len(rows), "abs_rel": round(float(values.mean()), 5),
            "change_mean": float(changes.mean()), "change_max": float(changes.max()),
        }))  # fmt: skip


if __name__ == "__main__":
    main()
