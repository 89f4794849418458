"""A tiny regression task for exercising the training loop (also run under ``accelerate launch``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn
from torch.utils.data import Dataset

from z3d.train.sampler import sample_generator


class _Pairs(Dataset):
    def __init__(self, n: int = 64, seed: int = 0):
        gen = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 8, generator=gen)
        self.y = self.x @ torch.randn(8, 3, generator=gen) / 3 + 0.5

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int):
        return self.x[i], self.y[i]


class RegressionTask:
    def build_model(self) -> nn.Module:
        torch.manual_seed(0)
        return nn.Sequential(nn.Linear(8, 16), nn.GELU(), nn.Linear(16, 3))

    def train_dataset(self) -> Dataset:
        return _Pairs(64, seed=0)

    def val_dataset(self) -> Dataset:
        return _Pairs(16, seed=1)

    def collate(self, items):
        x = torch.stack([it[0][0] for it in items])
        y = torch.stack([it[0][1] for it in items])
        return {"x": x, "y": y, "positions": [it[1] for it in items]}

    def loss(self, model, batch, *, seed: int):
        # Per-sample input noise from the stream position: independent of the process layout.
        noise = torch.stack([torch.randn(8, generator=sample_generator(seed, p)) for p in batch["positions"]])
        pred = model(batch["x"] + 0.05 * noise)
        loss = ((pred.float() - batch["y"]) ** 2).mean()
        return loss, {"mse": loss.detach()}

    def export(self, model: nn.Module, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        save_file(
            {k: v.contiguous() for k, v in model.state_dict().items()}, str(directory / "model.safetensors")
        )
        (directory / "config.json").write_text(json.dumps({"arch": "regression"}))


if __name__ == "__main__":
    from z3d.train.loop import TrainConfig, train
    from z3d.train.optim import OptimConfig

    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--steps", type=int, default=6)
    args = parser.parse_args()
    cfg = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        mixed_precision="no",
        log_every=1,
        val_every=0,
        ckpt_every=0,
        optim=OptimConfig(lr=1e-2),
    )
    train(RegressionTask(), cfg, out_dir=args.out, cpu=True)
