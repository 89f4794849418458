"""Where Z3D's one-source gap to reprojection comes from (docs/models.md, "Where the one-source gap comes from").

    python3 docs/analysis/seen_pixels.py --data data/toy112 --split test [--checkpoint toy] [--samples 80]

For each 1->1 sample (the first two per scene and bucket, as `z3d eval --max-per-scene 2`):
the checkpoint's Z3D depth (50 Euler steps), the reprojection baseline's, and their composite
(reprojection's z-buffered depth wherever a source point landed, Z3D's elsewhere), scored (seed 0) by
pixel-pooled AbsRel on the seen-and-observed pixels (aligned on those pixels alone, and as the
metrics align whole views), and on the seen pixels no source point reached. Samples with fewer
than 50 seen-and-observed pixels are skipped. Prints one line per quantity and the paired 95 %
bootstrap interval of Z3D - reprojection on the seen-and-observed pixels aligned alone.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from z3d.baselines.reprojection import reproject_to_targets
from z3d.eval.loading import build_methods, method_sources
from z3d.eval.metrics.alignment import align_with_config
from z3d.eval.runner import EvalConfig, iter_samples, target_pixels_seen
from z3d.model import source_depth_scale


def _abs_rel(depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float:
    return float(((depth - gt).abs() / gt)[mask].mean())


def _aligned(depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, config: EvalConfig) -> torch.Tensor:
    """``depth`` after the metrics' scale-and-shift alignment fitted on ``mask``."""
    return align_with_config(depth[None], gt[None], mask[None], config=config.alignment).depth[0].float()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default="toy")
    parser.add_argument("--samples", type=int, default=80)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = EvalConfig(protocol="1to1", split=args.split, max_per_scene=2)
    (z3d, repro), _ = build_methods(
        method_sources(args.checkpoint, protocol="1to1"), names=("Z3D", "Reprojection")
    )
    rows: dict[str, list[float]] = {}

    def add(name: str, value: float) -> None:
        rows.setdefault(name, []).append(value)

    for i, (_, sample) in enumerate(iter_samples(args.data, config)):
        if i >= args.samples:
            break
        src, tgt = sample.sources, sample.targets
        scale = float(source_depth_scale(src.depth[None], src.valid[None])[0])
        pred = z3d.pipeline(
            src.images, targets_cam_from_world=tgt.cam_from_world, targets_K=tgt.K,
            source_cam_from_world=src.cam_from_world, metric_scale=scale, num_steps=50, fov_tolerance=None,
        )  # fmt: skip
        out = reproject_to_targets(
            repro.source_depth(sample, scale).double(), src.K.double(), src.cam_from_world.double(),
            tgt.K.double(), tgt.cam_from_world.double(),
        )  # fmt: skip
        z, r, observed = pred.depth[0], out.depth[0].float(), out.is_observed[0]
        composite = torch.where(observed, r, z)
        gt, valid = tgt.depth[0], tgt.valid[0]
        seen = target_pixels_seen(sample)[0]
        seen_obs, seen_unobs = valid & seen & observed, valid & seen & ~observed
        if int(seen_obs.sum()) < 50:
            continue
        for name, depth in (("Z3D", z), ("composite", composite), ("reprojection", r)):
            alone = _aligned(depth, gt, seen_obs, config)
            whole = _aligned(depth, gt, valid, config)
            add(f"seen+observed, aligned alone: {name}", _abs_rel(alone, gt, seen_obs))
            add(f"seen+observed, views aligned: {name}", _abs_rel(whole, gt, seen_obs))
            if int(seen_unobs.sum()) > 20:
                add(f"seen, not observed: {name}", _abs_rel(whole, gt, seen_unobs))
        add("share of the seen pixels not observed", float(seen_unobs.sum() / (valid & seen).sum()))
    for name, values in rows.items():
        print(f"{name:48s} {np.mean(values):.4f}  (n={len(values)})")
    diff = np.array(rows["seen+observed, aligned alone: Z3D"]) - np.array(
        rows["seen+observed, aligned alone: reprojection"]
    )
    rng = np.random.default_rng(0)
    boot = [diff[rng.integers(0, len(diff), len(diff))].mean() for _ in range(4000)]
    low, high = np.percentile(boot, [2.5, 97.5])
    print(f"Z3D - reprojection, seen+observed aligned alone: {diff.mean():+.4f} [{low:+.4f}, {high:+.4f}]")


if __name__ == "__main__":
    main()
