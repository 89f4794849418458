"""One set of Z3D samples scored at several `seen_tolerance` values (docs/models.md, "The sources' depth where Z3D agrees").

    python3 docs/analysis/seen_tolerance.py --data data/toy112_val --split test --protocol 1to1 --out data/evals/sf/val_1to1

Runs the checkpoint's Z3D once per sample (50 Euler steps, the evaluation's per-sample seed) and
scores its point estimate (`Z3DConfig.point_estimate`: the samples' mean, or the conditional mean)
as it is, snapped to the reprojected source depth at each tolerance
(`z3d.model.keep_seen_depth`), and as the composite (every landed pixel), beside the
reprojection baseline, through `z3d.eval.runner.evaluate` (a `samples.jsonl` that
`z3d eval compare` reads; rerunning resumes).
"""

from __future__ import annotations

import argparse

import torch

from z3d.eval.loading import build_methods, method_sources
from z3d.eval.methods import MethodOutput
from z3d.eval.runner import EvalConfig, evaluate
from z3d.model import keep_seen_depth

TOLERANCES = (0.02, 0.05, 0.1, 0.2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--protocol", default="1to1")
    parser.add_argument("--checkpoint", default="toy")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    (z3d, repro), _ = build_methods(
        method_sources(args.checkpoint, protocol=args.protocol), names=("Z3D", "Reprojection")
    )
    last: dict = {}

    def predict(sample, scale: float, seed: int):
        key = (
            sample.meta.get("scene"),
            tuple(sample.meta["source_idx"]),
            tuple(sample.meta["target_idx"]),
            seed,
        )
        if last.get("key") != key:
            src, tgt = sample.sources, sample.targets
            last["pred"] = z3d.pipeline(
                src.images, targets_cam_from_world=tgt.cam_from_world, targets_K=tgt.K,
                source_cam_from_world=src.cam_from_world, metric_scale=scale, num_steps=50, seed=seed,
                fov_tolerance=None,
            )  # fmt: skip
            last["key"] = key
        return last["pred"]

    class Snapped:
        is_oracle, solver = False, "euler"

        def __init__(self, name: str, tolerance: float | None) -> None:
            self.name, self.tolerance = name, tolerance

        def predict(self, sample, *, scale: float, seed: int) -> MethodOutput:
            pred = predict(sample, scale, seed)
            depth = pred.depth[None]  # [1, S_tgt, H, W]: one sample drawn, so the point estimate either way
            if self.tolerance is not None:
                depth = keep_seen_depth(depth, pred.reprojected_depth, self.tolerance)
            return MethodOutput(depth=depth.mean(0), observed=pred.reprojected_depth > 0)

    methods = [Snapped("Z3D", None), *(Snapped(f"Z3D snap {t}", t) for t in TOLERANCES)]
    methods += [Snapped("Z3D composite", 1e9), repro]
    config = EvalConfig(protocol=args.protocol, split=args.split, max_per_scene=2, save_predictions=0)
    evaluate(methods, args.data, args.out, config=config)


if __name__ == "__main__":
    main()
