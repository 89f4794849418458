"""Benchmark: the vectorised co-visibility matrix against the per-pair reference loop.

Synthetic cameras walk through an analytic box room with a pillar (64x48 depth maps, no
renderer needed). For N = 200 and 1000 views the vectorised implementation computes the
full N x N matrix; the loop is timed on a random subset of ordered pairs in the same run and
extrapolated to all N*(N-1) pairs (it would take hours at N = 1000), and the values on that
subset are checked against the vectorised ones.

    python benchmarks/overlap.py [--sizes 200 1000] [--loop-pairs 400] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from z3d.data.overlap import (
    box_room_depth,
    box_room_intrinsics,
    directional_overlap,
    directional_overlap_loop,
    random_walk_cameras,
)

H, W = 48, 64


def _scene(num_views: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    cam_from_world = random_walk_cameras(num_views, rng=np.random.default_rng(seed))
    K = box_room_intrinsics(num_views, H, W)
    depth = box_room_depth(K, cam_from_world, H, W)
    return torch.from_numpy(depth), torch.from_numpy(K).float(), torch.from_numpy(cam_from_world).float()


def _bench(num_views: int, loop_pairs: int, seed: int) -> dict[str, float]:
    depth, K, cam_from_world = _scene(num_views, seed)
    start = time.perf_counter()
    o = directional_overlap(depth, K, cam_from_world)
    vec_s = time.perf_counter() - start
    rng = np.random.default_rng(seed)
    flat = rng.choice(num_views * num_views, size=min(loop_pairs, num_views * num_views), replace=False)
    pairs = [(int(f // num_views), int(f % num_views)) for f in flat]
    start = time.perf_counter()
    values = directional_overlap_loop(depth, K, cam_from_world, pairs)
    loop_s = time.perf_counter() - start
    reference = torch.stack([o[i, j] for i, j in pairs])
    total_pairs = num_views * (num_views - 1)
    return {
        "vec_s": vec_s,
        "loop_s_measured": loop_s,
        "loop_s_extrapolated": loop_s / len(pairs) * total_pairs,
        "pairs_timed": len(pairs),
        "max_abs_diff": float((values - reference).abs().max()),
        "mean_overlap": float(o.mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 1000])
    parser.add_argument("--loop-pairs", type=int, default=400, help="ordered pairs timed with the loop")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"co-visibility at {W}x{H}, {args.threads} threads, torch {torch.__version__}")
    print("loop: timed on a random subset of ordered pairs, extrapolated to all N*(N-1) pairs")
    header = f"{'N':>6} {'vectorised s':>13} {'loop s (extrap.)':>17} {'pairs timed':>12} {'speed-up':>9} {'max |diff|':>11}"
    print(header)
    for num_views in args.sizes:
        r = _bench(num_views, args.loop_pairs, args.seed)
        print(
            f"{num_views:>6} {r['vec_s']:>13.2f} {r['loop_s_extrapolated']:>17.1f} {r['pairs_timed']:>12d} "
            f"{r['loop_s_extrapolated'] / r['vec_s']:>8.1f}x {r['max_abs_diff']:>11.2e}"
        )


if __name__ == "__main__":
    main()
