"""Benchmark: SceneDataset samples per second through a DataLoader with 0 and 2 workers.

Writes a few analytic box-room scenes (112x112, 24 views, with LDI) to a temporary root,
mines them, then times ``num_batches`` batches of 2 -> 4 samples with ``num_workers`` 0 and 2
(reported with and without the first batch, which pays the worker start-up).

    python benchmarks/data_throughput.py [--scenes 4] [--res 112] [--batch 8] [--batches 25]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from z3d.data.dataset import SceneDataset
from z3d.data.mining import mine_scene
from z3d.data.overlap import box_room_scene
from z3d.data.sample import collate
from z3d.data.scene import write_scene


def _make_root(root: Path, *, num_scenes: int, res: int, num_views: int) -> None:
    for idx in range(num_scenes):
        scene = box_room_scene(
            f"room_{idx:03d}", num_views=num_views, height=res, width=res, seed=idx, with_ldi=True
        )
        mine_scene(write_scene(scene, root))


def _samples_per_second(
    ds: SceneDataset, *, batch: int, num_batches: int, workers: int
) -> tuple[float, float]:
    """(samples/s including worker start-up, samples/s after the first batch)."""
    loader = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=workers, collate_fn=collate)
    start = time.perf_counter()
    seen, steady_start, steady_seen = 0, 0.0, 0
    for step, sample in enumerate(loader):
        seen += sample.sources.images.shape[0]
        if step == 0:
            steady_start, steady_seen = time.perf_counter(), seen
        if step + 1 == num_batches:
            break
    end = time.perf_counter()
    return seen / (end - start), (seen - steady_seen) / max(end - steady_start, 1e-9)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--res", type=int, default=112)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--batches", type=int, default=25)
    args = parser.parse_args()
    torch.set_num_threads(1)  # each worker is one process; keep the main process from oversubscribing
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        _make_root(root, num_scenes=args.scenes, res=args.res, num_views=args.views)
        ds = SceneDataset(root, "train", num_sources=2, num_targets=4, length=args.batch * args.batches)
        print(f"2->4 samples at {args.res}x{args.res} with LDI, batch {args.batch}, {args.batches} batches")
        for workers in (0, 2):
            total, steady = _samples_per_second(
                ds, batch=args.batch, num_batches=args.batches, workers=workers
            )
            print(
                f"num_workers={workers}: {total:7.1f} samples/s with start-up, {steady:7.1f} samples/s after the "
                f"first batch ({steady * 6:7.1f} views/s)"
            )


if __name__ == "__main__":
    main()
