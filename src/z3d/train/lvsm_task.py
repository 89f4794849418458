"""Training the LVSM view synthesiser of the LVSM + 3DFM baseline (DECISIONS §12).

LVSM learns RGB only: the 3DFM is not involved in training (it runs on LVSM's output at
evaluation, :class:`~z3d.baselines.lvsm.LVSMPlus3DFM`). Poses are expressed in source 0's
camera frame with translations divided by source 0's GT median depth (Z3D's scale rule).

With ``single_source_prob > 0`` a batch keeps only source 0 with that probability (drawn
from the run seed and the batch's first stream position, so a resumed run replays it),
which lets one model serve both the 1 -> 1 and the 2 -> 4 protocols.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from z3d.baselines.lvsm import LVSM, LVSMConfig, LVSMLossConfig, load_lvsm, lvsm_loss, save_lvsm
from z3d.data.sample import Z3DSample
from z3d.model import source_depth_scale
from z3d.train.dd_task import BaselineDataConfig, collate_positioned
from z3d.train.frozen_backbone import scene_dataset, val_scene_dataset
from z3d.train.loop import TrainConfig, unwrap_model
from z3d.train.optim import OptimConfig
from z3d.train.sampler import sample_generator
from z3d.utils.io import resolve_model_dir

__all__ = ["LVSM_PRESETS", "LVSMTask", "LVSMTrainConfig", "lvsm_toy"]


@dataclass(frozen=True, kw_only=True)
class LVSMTrainConfig:
    """Everything an LVSM run needs (saved as the run's ``run_config.json``).

    Attributes:
        model: the synthesiser.
        loss: the loss weights.
        data: the training / validation samples.
        train: the loop's settings.
        single_source_prob: probability that a batch keeps only source 0.
        init: an LVSM model directory (or a run directory with ``model/``) to start from.
    """

    model: LVSMConfig = field(default_factory=LVSMConfig)
    loss: LVSMLossConfig = field(default_factory=LVSMLossConfig)
    data: BaselineDataConfig = field(default_factory=BaselineDataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    single_source_prob: float = 0.0
    init: str | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.single_source_prob <= 1.0:
            raise ValueError(
                f"LVSMTrainConfig.single_source_prob must be in [0, 1], got {self.single_source_prob}"
            )


class LVSMTask:
    """:class:`~z3d.train.loop.TrainTask` of the LVSM view synthesiser.

    Args:
        config: the run's configuration.
    """

    def __init__(self, config: LVSMTrainConfig) -> None:
        if not config.data.root:
            raise ValueError("data.root: no dataset directory given (pass --data DIR)")
        self.config = config

    def build_model(self) -> LVSM:
        if self.config.init:
            loaded = load_lvsm(resolve_model_dir(self.config.init))
            if loaded.config != self.config.model:
                raise ValueError(f"init: {self.config.init} has a different LVSMConfig than this run's model")
            return loaded.train()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.train.seed)  # the init is part of the run's seed
            return LVSM(self.config.model)

    def train_dataset(self) -> Dataset:
        return scene_dataset(self.config.data, self.config.data.split)

    def val_dataset(self) -> Dataset | None:
        return val_scene_dataset(self.config.data)

    def collate(self, items: list[tuple[Z3DSample, int]]) -> dict[str, Any]:
        return collate_positioned(items)

    def num_sources_for(self, positions: tuple[int, ...], *, seed: int, available: int) -> int:
        """How many source views a batch keeps (1 with ``single_source_prob``, else all)."""
        if available == 1 or self.config.single_source_prob == 0.0:
            return available
        draw = torch.rand(1, generator=sample_generator(seed, positions[0])).item()
        return 1 if draw < self.config.single_source_prob else available

    def loss(
        self, model: nn.Module, batch: dict[str, Any], *, seed: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        sample: Z3DSample = batch["sample"]
        device = next(model.parameters()).device
        src, tgt = sample.sources, sample.targets
        k = self.num_sources_for(batch["positions"], seed=seed, available=src.num_views)
        scale = source_depth_scale(src.depth, src.valid).to(device)  # GT scale in training (DECISIONS §5)
        pred = model(
            src.images[:, :k].to(device),
            src_K=src.K[:, :k].to(device),
            src_cam_from_world=src.cam_from_world[:, :k].to(device),
            tgt_K=tgt.K.to(device),
            tgt_cam_from_world=tgt.cam_from_world.to(device),
            scale=scale,
        )
        return lvsm_loss(pred, tgt.images.to(device), self.config.loss)

    def export(self, model: nn.Module, directory: Path) -> None:
        save_lvsm(unwrap_model(model), directory)


def lvsm_toy() -> LVSMTrainConfig:
    """LVSM on the toy world at 112², 2 -> 4 sequences with half the batches 1 -> 4.

    14-px patches (8 x 8 tokens per view, the 3DFM's grid; LVSM's 8-px patches cost 4x more
    on a CPU), width 192, 6 blocks; pixel MSE + 0.5 x gradient L1. Sized for about 45 min on
    2 CPU cores (see docs/training.md for the throughput).
    """
    return LVSMTrainConfig(
        model=LVSMConfig(patch_size=14, width=192, depth=6, num_heads=4),
        loss=LVSMLossConfig(mse_weight=1.0, gradient_weight=0.5),
        data=BaselineDataConfig(num_sources=2, num_targets=4, resolution=(112, 112)),
        single_source_prob=0.5,
        train=TrainConfig(
            steps=3000,
            batch_size=4,
            ema_decay=0.998,
            optim=OptimConfig(lr=4e-4),
            log_every=20,
            val_every=500,
            ckpt_every=500,
        ),
    )


LVSM_PRESETS = {"lvsm_toy": lvsm_toy}
