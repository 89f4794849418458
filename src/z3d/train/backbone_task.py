"""Training a 3D foundation model (our VGGT) the way VGGT is trained: the ``backbone`` task.

Per sample (VGGT.md §6): every GT pose is re-expressed relative to view 0, so the world frame is
the first camera (OpenCV); the scene scale is normalised by the mean Euclidean distance of the
valid GT points to that origin, which divides depth, point maps and translations alike. The
loss is VGGT's: Huber on the 9-d pose encoding over the camera head's iterations, plus the
confidence-weighted depth and point-map losses (:mod:`z3d.losses`).

Batches hold a random number of views (``min_views..max_views``): every item carries
``max_views`` views (the anchor first) and :meth:`BackboneTask.collate` keeps the first ``S``,
with ``S`` drawn from the task seed and the batch's first stream position. The draw therefore
depends on the per-process batch, not on the global data order, which the loop keeps fixed.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from z3d.backbones.vggt import VGGT, VGGTConfig, vggt_toy_config
from z3d.data.sample import Views, stack_views
from z3d.data.view_sets import BackboneBatch, ViewSetDataset, normalize_to_first_view
from z3d.losses.camera import CameraLossConfig, camera_loss
from z3d.losses.depth import ConfidenceLossConfig, depth_loss
from z3d.losses.points import point_loss
from z3d.train.loop import TrainConfig
from z3d.train.optim import OptimConfig
from z3d.utils.shapes import check_shapes

__all__ = [
    "BACKBONE_PRESETS",
    "BackboneTask",
    "BackboneTaskConfig",
    "backbone_toy_preset",
]


def _truncate_views(views: Views, num_views: int) -> Views:
    return Views(
        images=views.images[:num_views],
        depth=views.depth[:num_views],
        valid=views.valid[:num_views],
        K=views.K[:num_views],
        cam_from_world=views.cam_from_world[:num_views],
    )


def _load_initial_weights(model: VGGT, directory: Path) -> None:
    """Strictly load a z3d backbone directory into ``model`` (same architecture required)."""
    from z3d.backbones.checkpoint import (
        WEIGHTS_NAME,
        load_state_dict_into,
        read_backbone_config,
        read_state_dict,
    )

    _, config = read_backbone_config(directory)
    if config != model.config:
        raise ValueError(f"BackboneTaskConfig.init_from: {directory} holds a different model config")
    state = read_state_dict(directory / WEIGHTS_NAME)
    load_state_dict_into(model, state, source=str(directory / WEIGHTS_NAME))


def _attention_backend(kind: str) -> AbstractContextManager:
    if kind == "math":
        from torch.nn.attention import SDPBackend, sdpa_kernel

        return sdpa_kernel(SDPBackend.MATH)
    return nullcontext()


# -- task -----------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class BackboneTaskConfig:
    """What ``z3d train backbone`` trains, on what, with which loss.

    Attributes:
        data_root: dataset root with mined ``<split>/<scene>/`` directories.
        train_split / val_split: splits to train on / to report a validation loss on (None: no
            validation).
        min_views / max_views: views per batch, drawn uniformly per batch.
        overlap_range: co-visibility of the other views with the anchor (see ViewSetDataset).
        epoch_length: items per epoch of the training stream (each draws a fresh view set).
        seed: seed of the view sets and the per-batch view count.
        model: the VGGT to train.
        init_from: a z3d backbone directory (``config.json`` + ``model.safetensors``) whose
            weights start the run, e.g. to continue a finished run; its config must be ``model``.
            None trains from scratch.
        sdpa_backend: ``"math"`` forces PyTorch's unfused attention. On CPU under bf16 autocast
            the fused flash kernel's backward is several times slower than the math path at
            this model's head width (24), about 15-20% of a step.
        camera / depth / points: loss settings; the ``*_weight`` fields weigh them.
    """

    data_root: str = ""
    train_split: str = "train"
    val_split: str | None = None
    min_views: int = 2
    max_views: int = 4
    overlap_range: tuple[float, float] = (0.1, 0.95)
    epoch_length: int = 1_000_000
    seed: int = 0
    model: VGGTConfig = field(default_factory=vggt_toy_config)
    init_from: str | None = None
    sdpa_backend: Literal["default", "math"] = "default"
    camera: CameraLossConfig = CameraLossConfig()
    depth: ConfidenceLossConfig = ConfidenceLossConfig()
    points: ConfidenceLossConfig = ConfidenceLossConfig()
    camera_weight: float = 5.0
    depth_weight: float = 1.0
    points_weight: float = 1.0

    def __post_init__(self) -> None:
        if not 1 <= self.min_views <= self.max_views:
            raise ValueError(
                f"BackboneTaskConfig: need 1 <= min_views ({self.min_views}) <= max_views ({self.max_views})"
            )
        lo, hi = self.overlap_range
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError(
                f"BackboneTaskConfig.overlap_range: need 0 <= lo < hi <= 1, got {self.overlap_range}"
            )


class BackboneTask:
    """The :class:`~z3d.train.loop.TrainTask` of VGGT-style backbone training.

    Args:
        config: the task configuration.
    """

    def __init__(self, config: BackboneTaskConfig):
        self.config = config

    def build_model(self) -> nn.Module:
        torch.manual_seed(self.config.seed)
        model = VGGT(self.config.model)
        # DINO's mask token serves masked-image pre-training only; freezing it leaves no
        # parameter without a gradient (which multi-process DDP would reject).
        mask_token = getattr(model.aggregator.patch_embed, "mask_token", None)
        if isinstance(mask_token, nn.Parameter):
            mask_token.requires_grad_(False)
        if self.config.init_from is not None:
            _load_initial_weights(model, Path(self.config.init_from))
        return model

    def _dataset(self, split: str, length: int | None) -> ViewSetDataset:
        if not self.config.data_root:
            raise ValueError("BackboneTaskConfig.data_root: no dataset root given (--data)")
        c = self.config
        return ViewSetDataset(
            c.data_root,
            split,
            num_views=c.max_views,
            overlap_range=c.overlap_range,
            seed=c.seed,
            length=length,
        )

    def train_dataset(self) -> Dataset:
        return self._dataset(self.config.train_split, self.config.epoch_length)

    def val_dataset(self) -> Dataset | None:
        return None if self.config.val_split is None else self._dataset(self.config.val_split, None)

    def num_views_for(self, first_position: int) -> int:
        """The batch's view count, a function of the task seed and its first stream position."""
        c = self.config
        rng = np.random.default_rng((c.seed, 7, int(first_position)))
        return int(rng.integers(c.min_views, c.max_views + 1))

    def collate(self, items: list[tuple[Views, int]]) -> BackboneBatch:
        """Keep the first ``S`` views of each item, stack, and normalise to the first camera."""
        if not items:
            raise ValueError("items: cannot collate an empty batch")
        positions = tuple(int(p) for _, p in items)
        num_views = self.num_views_for(min(positions))
        views = [_truncate_views(v, num_views) for v, _ in items]
        return normalize_to_first_view(stack_views(views), positions=positions)  # [B, S, ...]

    def loss(
        self, model: nn.Module, batch: BackboneBatch, *, seed: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """VGGT's training loss on one batch (no stochastic term, so ``seed`` is unused)."""
        c = self.config
        device = next(model.parameters()).device
        check_shapes(images=(batch.images, "B S 3 H W"), depth=(batch.depth, "B S H W"))
        with _attention_backend(c.sdpa_backend):
            out = model(batch.images.to(device))
        depth, valid = batch.depth.to(device), batch.valid.to(device)
        total = depth.new_zeros(())
        details: dict[str, torch.Tensor] = {}
        if out.pose_enc_list is not None and c.camera_weight > 0:
            loss_cam, d = camera_loss(out.pose_enc_list, batch.pose_enc.to(device), config=c.camera)
            total, details = total + c.camera_weight * loss_cam, {**details, **d, "camera": loss_cam.detach()}
        if out.depth is not None and c.depth_weight > 0:
            loss_depth, d = depth_loss(out.depth, depth, out.depth_conf, valid, config=c.depth)
            total, details = (
                total + c.depth_weight * loss_depth,
                {**details, **d, "depth": loss_depth.detach()},
            )
        if out.world_points is not None and c.points_weight > 0:
            loss_pts, d = point_loss(
                out.world_points, batch.points.to(device), out.world_points_conf, valid, config=c.points
            )
            total, details = total + c.points_weight * loss_pts, {**details, **d, "points": loss_pts.detach()}
        return total, details

    def export(self, model: nn.Module, directory: Path) -> None:
        """Write ``config.json`` + ``model.safetensors`` (the loop passes the EMA weights)."""
        from z3d.backbones.checkpoint import save_pretrained

        save_pretrained(model, directory, arch="vggt_toy")


# -- presets --------------------------------------------------------------------------------
def toy_model_config(
    *, embed_dim: int = 96, depth: int = 8, num_heads: int = 4, dpt_features: int = 64
) -> VGGTConfig:
    """:func:`~z3d.backbones.vggt.vggt_toy_config` at 112² with a chosen DPT head width."""
    cfg = vggt_toy_config(embed_dim=embed_dim, depth=depth, num_heads=num_heads, img_size=112)
    return replace(
        cfg,
        depth_head=replace(cfg.depth_head, features=dpt_features),
        point_head=replace(cfg.point_head, features=dpt_features),
    )


def backbone_toy_preset() -> tuple[TrainConfig, BackboneTaskConfig]:
    """The tiny toy-world backbone (``vggt_toy_config()``: width 96, depth 8, 4 heads, 112²).

    Sized to train in about 45 minutes on 2 shared CPU cores with one torch thread
    (docs/models.md has the command, data and measured metrics).
    """
    train = TrainConfig(
        steps=1200,
        batch_size=4,
        optim=OptimConfig(
            lr=5e-4, betas=(0.9, 0.95), weight_decay=0.05, warmup_frac=0.03, constant_until_frac=0.5
        ),
        ema_decay=0.995,
        mixed_precision="auto",
        log_every=10,
        val_every=0,
        ckpt_every=100,
        num_workers=1,
        seed=0,
    )
    return train, BackboneTaskConfig(min_views=1, max_views=4, model=toy_model_config())


BACKBONE_PRESETS = {"toy": backbone_toy_preset}
