"""bf16 autocast vs fp32 on the same tiny Z3D training run: loss curves and speed, measured in one run.

Builds a few analytic box-room scenes, a random toy-sized VGGT (the DiT learns the tokens of
a random backbone just as well) and, by default, a feature cache, then trains the toy preset
twice with identical data order, initialisation and noise: once with ``mixed_precision="no"``
(fp32) and once with ``"bf16"`` (autocast; fp32 master weights, optimiser state and loss).
It prints both loss curves as windowed means, their largest relative difference, and the
time per optimiser step of each (first ``--warmup`` steps excluded) with the speed ratio.

bf16 pays off once matmuls dominate: on CPUs with AMX a bf16 matmul runs several times
faster than fp32, but a tiny model is dispatch-bound and may gain little; ``--embed-dim`` and
``--on-the-fly`` (the backbone runs every step, also in bf16) make the matmuls count.

    python benchmarks/bf16_training.py                     # toy DiT (width 192), cached features
    python benchmarks/bf16_training.py --on-the-fly --steps 60
    python benchmarks/bf16_training.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from z3d.backbones.checkpoint import save_pretrained
from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.data.dataset import SceneDataset
from z3d.data.mining import mine_scene
from z3d.data.overlap import box_room_scene
from z3d.data.scene import write_scene
from z3d.train.features import write_feature_cache
from z3d.train.loop import TrainConfig
from z3d.train.optim import OptimConfig
from z3d.train.z3d_task import Z3DTrainConfig, run_z3d_training, z3d_toy_stage1
from z3d.utils.config import config_to_dict
from z3d.utils.runtime import bf16_supported


def build_world(root: Path, *, num_scenes: int, res: int, embed_dim: int) -> tuple[Path, Path, Path]:
    """Scenes, a saved random backbone and a 1to1 feature cache under ``root``."""
    for i in range(num_scenes):
        scene = box_room_scene(f"room{i}", num_views=12, height=res, width=res, seed=i)
        mine_scene(write_scene(scene, root / "data"))
    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=embed_dim, depth=8, num_heads=4, img_size=res)).eval()
    save_pretrained(backbone, root / "backbone", arch="vggt_toy")
    dataset = SceneDataset(root / "data", "train", num_sources=1, num_targets=1, load_ldi=False)
    info = {"arch": "vggt_toy", "config": config_to_dict(backbone.config)}
    write_feature_cache(backbone, dataset, root / "cache", backbone_info=info, shard_size=64)
    return root / "data", root / "backbone", root / "cache"


def run_config(args, data: Path, backbone: Path, cache: Path | None, precision: str) -> Z3DTrainConfig:
    base = z3d_toy_stage1(token_dim=2 * args.embed_dim)
    return replace(
        base,
        backbone=str(backbone),
        data=replace(
            base.data, root=str(data), resolution=None, features=None if cache is None else str(cache)
        ),
        train=TrainConfig(
            steps=args.steps,
            batch_size=args.batch_size,
            mixed_precision=precision,  # type: ignore[arg-type]
            log_every=10,
            val_every=0,
            ckpt_every=0,
            ema_decay=0.99,
            optim=OptimConfig(lr=args.lr),
        ),
        calibration_samples=32,
    )


def timed_run(config: Z3DTrainConfig, out: Path, *, warmup: int) -> tuple[list[float], float]:
    """Train; return the loss per step and the seconds per step after ``warmup`` steps."""
    stamps: dict[int, float] = {}

    def on_step(step: int, _loss: float) -> None:
        stamps[step] = time.perf_counter()

    # accelerate keeps one process-wide state; a second precision needs it reset (its tests do the same).
    from accelerate.state import AcceleratorState

    AcceleratorState._reset_state(True)
    result = run_z3d_training(config, out_dir=out, cpu=True, on_step=on_step)
    last = max(stamps)
    per_step = (stamps[last] - stamps[warmup]) / (last - warmup)
    return [v for _, v in result.history], per_step


def windows(values: list[float], size: int) -> list[float]:
    return [sum(values[i : i + size]) / len(values[i : i + size]) for i in range(0, len(values), size)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--embed-dim", type=int, default=96, help="toy backbone width; tokens are 2x this")
    parser.add_argument("--res", type=int, default=112)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=10, help="steps excluded from the timing")
    parser.add_argument("--window", type=int, default=15, help="steps per averaged loss point")
    parser.add_argument("--on-the-fly", action="store_true", help="run the backbone every step (no cache)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if not bf16_supported("cpu"):
        print("note: this CPU reports no AMX / AVX512-BF16; bf16 autocast will be emulated (slow)")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data, backbone, cache = build_world(
            root, num_scenes=args.scenes, res=args.res, embed_dim=args.embed_dim
        )
        results = {}
        for precision in ("no", "bf16"):
            config = run_config(args, data, backbone, None if args.on_the_fly else cache, precision)
            results[precision] = timed_run(config, root / f"run_{precision}", warmup=args.warmup)
    (fp32, t32), (bf16, t16) = results["no"], results["bf16"]
    w32, w16 = windows(fp32, args.window), windows(bf16, args.window)
    print(f"Z3D toy training, {args.steps} steps, batch {args.batch_size}, tokens {2 * args.embed_dim}-d, "
          f"{'backbone on the fly' if args.on_the_fly else 'cached features'}, {torch.get_num_threads()} threads")  # fmt: skip
    print(f"{'steps':>11}  {'fp32':>8}  {'bf16':>8}  {'rel diff':>8}")
    for i, (a, b) in enumerate(zip(w32, w16)):
        lo, hi = i * args.window + 1, min(args.steps, (i + 1) * args.window)
        print(f"{lo:>5}-{hi:<5}  {a:8.4f}  {b:8.4f}  {abs(b - a) / a:8.2%}")
    worst = max(abs(b - a) / a for a, b in zip(w32, w16))
    fell = (w32[-1] / w32[0], w16[-1] / w16[0])
    print(
        f"largest windowed relative difference: {worst:.2%}; loss end/start fp32 {fell[0]:.3f}, bf16 {fell[1]:.3f}"
    )
    print(
        f"time per step: fp32 {1e3 * t32:.1f} ms, bf16 {1e3 * t16:.1f} ms -> bf16 speed-up x{t32 / t16:.2f}"
    )
    if args.json is not None:
        payload = {"fp32": fp32, "bf16": bf16, "seconds_per_step": {"fp32": t32, "bf16": t16},
                   "max_windowed_rel_diff": worst, "args": {k: str(v) for k, v in vars(args).items()}}  # fmt: skip
        args.json.write_text(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
