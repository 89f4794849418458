"""A room-box layout from the source depth as the fill of the pixels no source point reached (docs/models.md).

    python3 docs/analysis/layout_fill.py --data data/toy112_val --split test [--gt-layout] [--samples 80]

Toy-world rooms stand in a z-up world with axis-aligned walls. For each 1->1 sample (the first
two per scene and bucket, as `z3d eval --max-per-scene 2`; the evaluation's seed 0) the source's
3DFM depth (the reprojection baseline's, in the units `z3d eval` passes) — or with `--gt-layout`
the dataset's source depth — is lifted to world points; the floor and ceiling are the medians of
the points within 0.2 m of the 1st / 99th height percentile, and a wall is the median of the
mid-height points within 0.2 m of the 1st / 99th percentile along x or y when at least 8 % of
them lie there (walls the source does not see stay open). The box is ray-cast into the target.

Printed, against Z3D's depth (its point estimate, one Euler step): the unaligned AbsRel on the
pixels no source sees whose ray leaves the box through the floor and whose GT is the floor;
then, with every view aligned as the metrics align it, AbsRel over all valid and over the unseen
pixels of (a) the box depth wherever no source point landed, (b) the geometric mean of the two
there, (c) the smaller of the two wherever the box is finite, (d) the box depth wherever the ray
leaves through the floor or ceiling, no point landed and Z3D is within T of the box, each paired
with Z3D's own (95 % bootstrap intervals).
"""

from __future__ import annotations

import argparse
import json
from itertools import islice
from pathlib import Path

import numpy as np
import torch

from z3d.baselines.reprojection import reproject_to_targets
from z3d.eval.compare import paired_comparison
from z3d.eval.loading import build_methods, method_sources
from z3d.eval.metrics.alignment import align_with_config
from z3d.eval.runner import EvalConfig, iter_samples, sample_id, sample_seed, target_pixels_seen
from z3d.geometry.cameras import invert_rigid
from z3d.geometry.projection import camera_rays, unproject_depth
from z3d.model import source_depth_scale

Plane = tuple[int, float, int]  # (world axis, value, side): inside where side * (p[axis] - value) > 0


def _cluster_median(values: np.ndarray, edge: float) -> tuple[float, float]:
    """The median of ``values`` within 0.2 m of ``edge``, and the share of them that lie there."""
    near = values[np.abs(values - edge) < 0.2]
    return float(np.median(near)), len(near) / max(len(values), 1)


def fit_box(points: np.ndarray) -> list[Plane]:
    """Floor, ceiling and the walls the points show, of a z-up axis-aligned room ``[N, 3]``."""
    z = points[:, 2]
    floor, _ = _cluster_median(z, float(np.percentile(z, 1.0)))
    ceiling, ceiling_share = _cluster_median(z, float(np.percentile(z, 99.0)))
    planes: list[Plane] = [(2, floor, +1)]
    if ceiling_share > 0.03 and ceiling - floor > 2.2:
        planes.append((2, ceiling, -1))
    mid = points[(z > floor + 0.3) & (z < floor + 2.2)]
    for axis in (0, 1):
        if len(mid) < 50:
            break
        coord = mid[:, axis]
        for q, side in ((1.0, +1), (99.0, -1)):
            value, share = _cluster_median(coord, float(np.percentile(coord, q)))
            if share > 0.08:
                planes.append((axis, value, side))
    return planes


def render_box(planes: list[Plane], K, cam_from_world, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """z-depth of the box's inside at each pixel (inf where no plane closes the ray) and the plane index.

    Shapes: K [3, 3], cam_from_world [4, 4] (arrays or tensors, float64) -> depth [H, W] float64,
    plane [H, W] int (-1: none).
    """
    origins, rays = camera_rays(
        torch.as_tensor(K), invert_rigid(torch.as_tensor(cam_from_world)), H, W
    )  # [H, W, 3] each, world frame; a ray's camera-frame z is 1
    origin, ray_world = origins[0, 0].numpy(), rays.reshape(-1, 3).numpy()  # [3], [HW, 3]
    depth = np.full(len(ray_world), np.inf)
    plane = np.full(len(ray_world), -1)
    for index, (axis, value, side) in enumerate(planes):
        if side * (origin[axis] - value) <= 0:  # the camera is outside this plane
            continue
        towards = ray_world[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            hit = (value - origin[axis]) / towards
        take = (side * towards < 0) & (hit > 0) & (hit < depth)
        depth = np.where(take, hit, depth)
        plane = np.where(take, index, plane)
    return depth.reshape(H, W), plane.reshape(H, W)


def _abs_rel(depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float:
    return float(((depth - gt).abs() / gt)[mask].mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default="toy")
    parser.add_argument("--samples", type=int, default=80)
    parser.add_argument("--gt-layout", action="store_true", help="fit the box to the dataset's source depth")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = EvalConfig(protocol="1to1", split=args.split, max_per_scene=2)
    (z3d, repro), _ = build_methods(
        method_sources(args.checkpoint, protocol="1to1"), names=("Z3D", "Reprojection"), num_steps=1
    )
    rows: dict[str, list[float]] = {}

    def add(name: str, value: float) -> None:
        rows.setdefault(name, []).append(value)

    for _, sample in islice(iter_samples(args.data, config), args.samples):
        src, tgt = sample.sources, sample.targets
        gt, valid = tgt.depth[0], tgt.valid[0]
        unseen = valid & ~target_pixels_seen(sample)[0]
        if int(unseen.sum()) < 50:
            continue
        scale = float(source_depth_scale(src.depth[None], src.valid[None])[0])
        seed = sample_seed(0, sample_id(sample.meta))
        z = z3d.predict(sample, scale=scale, seed=seed).depth[0]
        source_depth = repro.source_depth(sample, scale).double()  # [S_src, H, W]
        landed = reproject_to_targets(
            source_depth,
            src.K.double(),
            src.cam_from_world.double(),
            tgt.K.double(),
            tgt.cam_from_world.double(),
        ).is_observed[0]
        fit_depth = src.depth.double() if args.gt_layout else source_depth
        # the exact inverse of the stored float32 pose (the tables' numbers; invert_rigid's R^T
        # differs by ~1e-7, which the IRLS alignment's default floor turns into ~1e-4 of AbsRel)
        world = unproject_depth(
            fit_depth, src.K.double(), world_from_cam=torch.linalg.inv(src.cam_from_world.double())
        ).reshape(-1, 3)  # [S_src·H·W, 3]
        keep = torch.isfinite(world).all(-1) & (fit_depth.reshape(-1) > 0)
        planes = fit_box(world[keep].numpy())
        H, W = gt.shape
        box, plane = render_box(planes, tgt.K[0].double(), tgt.cam_from_world[0].double(), H, W)
        box, plane = torch.from_numpy(box).float(), torch.from_numpy(plane)
        finite = torch.isfinite(box)
        scene_dir = Path(args.data) / args.split / sample.meta["scene"]
        instance = torch.from_numpy(np.load(scene_dir / "instance.npy")[sample.meta["target_idx"][0]])
        floor_id = next(
            int(x["id"])
            for x in json.loads((scene_dir / "scene.json").read_text())["meta"]["instances"]
            if x["name"] == "floor"
        )
        on_floor = unseen & finite & (plane == 0) & (instance == floor_id)
        if int(on_floor.sum()) > 20:
            add("unseen GT-floor pixels, unaligned: Z3D", _abs_rel(z, gt, on_floor))
            add("unseen GT-floor pixels, unaligned: box", _abs_rel(box, gt, on_floor))
        flat = finite & ((plane == 0) | (plane == 1))  # the ray leaves through the floor or the ceiling
        box_safe = box.clamp(max=1e3)
        candidates = {
            "Z3D": z,
            "(a) box where no point landed": torch.where(~landed & finite, box, z),
            "(b) geometric mean there": torch.where(~landed & finite, (z * box_safe).sqrt(), z),
            "(c) min(Z3D, box)": torch.where(finite, torch.minimum(z, box), z),
            **{
                f"(d) snapped to floor/ceiling, T = {T}": torch.where(
                    flat & ~landed & ((z / box_safe - 1).abs() < T), box, z
                )
                for T in (0.05, 0.1, 0.2)
            },
        }
        for name, depth in candidates.items():
            aligned = (
                align_with_config(depth[None], gt[None], valid[None], config=config.alignment)
                .depth[0]
                .float()
            )
            add(f"all: {name}", _abs_rel(aligned, gt, valid))
            add(f"unseen: {name}", _abs_rel(aligned, gt, unseen))
    print(
        f"{args.data} {args.split} 1to1, layout from the {'dataset' if args.gt_layout else '3DFM'} source depth"
    )
    for name, values in rows.items():
        print(f"{name:52s} {np.mean(values):.4f} (n={len(values)})")
    for pixels in ("all", "unseen"):
        for name, values in rows.items():
            if name.startswith(f"{pixels}: ("):
                pairs = [
                    {"method": method, "sample_id": i, "abs_rel": v}
                    for method, column in ((name, values), ("Z3D", rows[f"{pixels}: Z3D"]))
                    for i, v in enumerate(column)
                ]
                c = paired_comparison(pairs, a=name, b="Z3D", metric="abs_rel")  # as z3d eval compare
                print(f"{name:52s} - Z3D {c.mean_diff:+.4f} [{c.ci_low:+.4f}, {c.ci_high:+.4f}]")


if __name__ == "__main__":
    main()
