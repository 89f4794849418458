"""What the pixels no source sees are, and how Z3D and reprojection score on each kind (docs/models.md).

    python3 docs/analysis/unseen_surfaces.py --data data/toy112 --split test [--protocol 1to1] [--samples 80]

For each sample (the first two per scene and bucket, as `z3d eval --max-per-scene 2`; the evaluation's seed 0):
the checkpoint's Z3D depth (its point estimate; one Euler step, as `z3d eval --num-steps 1`) and the reprojection baseline's, each
target view aligned as the metrics align it (IRLS scale and shift over its valid pixels), then
pixel-pooled AbsRel on the target pixels no source sees (`target_pixels_seen`), split by the
toy world's instance map into the room's shell (floor, ceiling, walls) and the furniture. Prints
each kind's share of the unseen pixels, both methods' AbsRel on it, and Z3D's mean over
reprojection's there minus 1 with its 95 % interval (`z3d eval compare`'s paired bootstrap;
samples with fewer than 20 such pixels skipped).
"""

from __future__ import annotations

import argparse
import json
from itertools import islice
from pathlib import Path

import numpy as np
import torch

from z3d.eval.compare import paired_comparison
from z3d.eval.loading import build_methods, method_sources
from z3d.eval.metrics.alignment import align_with_config
from z3d.eval.runner import EvalConfig, iter_samples, sample_id, sample_seed, target_pixels_seen
from z3d.model import source_depth_scale

KINDS = ("floor", "ceiling", "walls", "furniture")


def instance_kinds(scene_dir: Path) -> dict[int, str]:
    """Instance id -> one of KINDS, from the scene's ``meta["instances"]``."""
    meta = json.loads((scene_dir / "scene.json").read_text())["meta"]
    return {int(inst["id"]): _kind(inst["name"]) for inst in meta["instances"]}


def _kind(name: str) -> str:
    if name in ("floor", "ceiling"):
        return name
    return "walls" if name.startswith("wall_") else "furniture"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--protocol", default="1to1", choices=("1to1", "2to4"))
    parser.add_argument("--checkpoint", default="toy")
    parser.add_argument("--samples", type=int, default=80)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = EvalConfig(protocol=args.protocol, split=args.split, max_per_scene=2)
    (z3d, repro), _ = build_methods(
        method_sources(args.checkpoint, protocol=args.protocol), names=("Z3D", "Reprojection"), num_steps=1
    )
    share: dict[str, list[float]] = {k: [] for k in KINDS}
    err: dict[tuple[str, str], list[float]] = {}
    for _, sample in islice(iter_samples(args.data, config), args.samples):
        src, tgt = sample.sources, sample.targets
        unseen = tgt.valid & ~target_pixels_seen(sample)  # [S_tgt, H, W]
        n_unseen = int(unseen.sum())
        if n_unseen == 0:
            continue
        scene_dir = Path(args.data) / args.split / sample.meta["scene"]
        kinds = instance_kinds(scene_dir)
        instance = torch.from_numpy(
            np.load(scene_dir / "instance.npy")[sample.meta["target_idx"]]
        )  # [S_tgt, H, W]
        scale = float(source_depth_scale(src.depth[None], src.valid[None])[0])
        seed = sample_seed(0, sample_id(sample.meta))  # as z3d eval draws it
        depths = {
            "Z3D": z3d.predict(sample, scale=scale, seed=seed).depth,
            "Reprojection": repro.predict(sample, scale=scale, seed=seed).depth,
        }
        aligned = {
            name: align_with_config(
                depth, tgt.depth, tgt.valid & torch.isfinite(depth), config=config.alignment
            ).depth.float()
            for name, depth in depths.items()
        }  # [S_tgt, H, W] each
        for kind in KINDS:
            ids = [i for i, k in kinds.items() if k == kind]
            mask = unseen & torch.isin(instance, torch.tensor(ids, dtype=instance.dtype))
            share[kind].append(float(mask.sum()) / n_unseen)
            for name, depth in aligned.items():
                rel = ((depth - tgt.depth).abs() / tgt.depth)[mask]
                err.setdefault((kind, name), []).append(
                    float(rel.mean()) if int(mask.sum()) >= 20 else float("nan")
                )
    print(f"{args.data} {args.split} {args.protocol}: {len(share['floor'])} samples")
    for kind in KINDS:
        z = np.array(err[(kind, "Z3D")])
        r = np.array(err[(kind, "Reprojection")])
        ok = np.isfinite(z) & np.isfinite(r)
        rows = [
            {"method": method, "sample_id": i, "abs_rel": float(v)}
            for method, values in (("Z3D", z[ok]), ("Reprojection", r[ok]))
            for i, v in enumerate(values)
        ]
        c = paired_comparison(rows, a="Z3D", b="Reprojection", metric="abs_rel")  # as z3d eval compare
        print(
            f"{kind:10s} share {np.mean(share[kind]):.3f}  n={c.num_pairs:3d}  Z3D {c.mean_a:.4f}  "
            f"reprojection {c.mean_b:.4f}  Z3D / reprojection - 1 {100 * (c.ratio - 1):+.1f} % "
            f"[{100 * (c.ratio_low - 1):+.1f}, {100 * (c.ratio_high - 1):+.1f}]"
        )


if __name__ == "__main__":
    main()
