"""Training Z3D with the shared loop (paper §3.2–3.3, supplement Tab. 2; DECISIONS §1–8).

Per batch: the source patch tokens at every DPT tap (sources encoded alone) condition the
denoiser; the target tokens at ``target_tap`` (encoded jointly after the sources) are the
clean signal; the target poses relative to source 0 are scaled by the ground-truth median
depth of source 0 (DECISIONS §5); one generator per sample, seeded by the run seed and the
sample's stream position, draws σ and ε, so the loss does not depend on the process layout.

Tokens come from the frozen backbone on the fly, or from a feature cache written by
``z3d features`` (:mod:`z3d.train.features`). The token standardiser is calibrated on the
target tokens of a calibration set before training and is saved with the weights. Stage 1
trains 1 -> 1; stage 2 trains 2 -> 4 starting from the stage-1 weights (``init``).

Only the denoiser and the standardiser are in the trained module's ``state_dict`` (so
checkpoints, EMA and DDP never carry the 3DFM); the backbone rides along outside the module
tree.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from z3d.backbones.base import fill_taps
from z3d.diffusion.dit import dit_tiny, dit_vggt_1b
from z3d.diffusion.objective import FLOW_LOSS_WEIGHTINGS
from z3d.losses import multiscale_gradient_l1
from z3d.model import Z3DConfig, Z3DModel, relative_pose12
from z3d.train.features import (
    CachedFeatures,
    FeatureCache,
    FeatureCaches,
    encode_features,
    source0_depth_scale,
)
from z3d.train.frozen_backbone import FrozenBackboneTask, Outside, scene_dataset, val_scene_dataset
from z3d.train.loop import TrainConfig, TrainResult, list_checkpoints, train, unwrap_model
from z3d.train.optim import OptimConfig
from z3d.train.sampler import sample_generator
from z3d.utils.config import config_to_dict
from z3d.utils.io import resolve_model_dir

log = logging.getLogger(__name__)
RUN_CONFIG_NAME = "run_config.json"  # the run directory's resolved config (as every `z3d train` family)
DEPTH_LOSS_INVARIANCES = ("none", "scale", "affine")  # Z3DTrainConfig.depth_loss_invariance


@dataclass(frozen=True, kw_only=True)
class Z3DDataConfig:
    """Where the training samples come from.

    Attributes:
        root: dataset root holding ``<split>/<scene>/`` (``--data``); unused with ``features``.
        split: split of the training samples.
        val_split: split of the validation loss; skipped when absent on disk.
        num_sources: source views per sample (stage 1: 1, stage 2: 2).
        num_targets: target views per sample (stage 1: 1, stage 2: 4).
        sequence_key: mined sequences to draw from (None: the setting's mined sequences).
        overlap_range: co-visibility band of the targets (see ``SceneDataset``).
        resolution: ``(H, W)`` the views are resized to; None keeps the stored size.
        length: items per epoch (None: one per mined sequence).
        seed: seed of the per-item generators.
        features: a feature cache (``z3d features``) to train from instead of the backbone.
        extra_features: further feature caches of the same kind (e.g. more rooms), appended
            to ``features`` as one training set.
        val_features: a feature cache of the validation samples.
    """

    root: str | None = None
    split: str = "train"
    val_split: str | None = "test"
    num_sources: int = 1
    num_targets: int = 1
    sequence_key: str | None = None
    overlap_range: tuple[float, float] | None = None
    resolution: tuple[int, int] | None = None
    length: int | None = None
    seed: int = 0
    features: str | None = None
    extra_features: tuple[str, ...] = ()
    val_features: str | None = None


@dataclass(frozen=True, kw_only=True)
class Z3DTrainConfig:
    """Everything a Z3D training run needs (saved as the run's ``run_config.json``).

    Attributes:
        stage: 1 (1 -> 1 from scratch) or 2 (2 -> 4, started from stage-1 weights via ``init``).
        model: the Z3D model; ``model.dit`` widths must equal the backbone's token dim.
        data: the samples.
        train: the loop's settings (per-device batch, steps, optimiser, EMA, precision).
        backbone: z3d directory of the frozen 3DFM (``--backbone``).
        init: a saved Z3D pipeline (or a run directory with ``model/``) to start from.
        effective_batch: when set, ``train.grad_accum`` is derived so that
            per-device batch x processes x accumulation equals it (DECISIONS §8).
        calibration_samples: training samples whose target tokens set the standardiser.
        recalibrate_on_init: recalibrate instead of keeping ``init``'s statistics.
        depth_loss_weight: weight of the mean absolute :func:`decoded_log_depth_residual`
            beside the velocity MSE (0, the paper's objective: the velocity MSE alone).
        depth_grad_loss_weight: weight of the gradient-matching term of the same decoded
            log-depth residual (:func:`z3d.losses.multiscale_gradient_l1`, scales 1, 2, 4):
            missing or blurred edges cost there what a global offset does not (0: off).
        flow_loss_weighting: ``"velocity"`` (the paper's: the velocity MSE, which weighs the
            clean-token error by 1/σ²) or ``"x0"`` (the MSE of the clean tokens the prediction
            implies, every σ alike; the high-noise end, where the sampler decides the structure,
            weighs as much as the last denoising steps).
        depth_loss_invariance: what the decoded-depth L1 is free of, per target view
            (:func:`depth_l1`): ``"none"``, ``"scale"`` (a depth scale) or ``"affine"`` (a
            scale and a shift, the evaluation's per-view alignment); the gradient term is
            free of a scale already.
    """

    stage: Literal[1, 2] = 1
    model: Z3DConfig
    data: Z3DDataConfig = field(default_factory=Z3DDataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    backbone: str | None = None
    init: str | None = None
    effective_batch: int | None = None
    calibration_samples: int = 64
    recalibrate_on_init: bool = False
    depth_loss_weight: float = 0.0
    depth_grad_loss_weight: float = 0.0
    flow_loss_weighting: Literal["velocity", "x0"] = "velocity"
    depth_loss_invariance: Literal["none", "scale", "affine"] = "none"

    def __post_init__(self) -> None:
        if self.depth_loss_invariance not in DEPTH_LOSS_INVARIANCES:
            raise ValueError(
                f"Z3DTrainConfig.depth_loss_invariance: expected one of {DEPTH_LOSS_INVARIANCES}, "
                f"got {self.depth_loss_invariance!r}"
            )
        if self.flow_loss_weighting not in FLOW_LOSS_WEIGHTINGS:
            raise ValueError(
                f"Z3DTrainConfig.flow_loss_weighting: expected one of {FLOW_LOSS_WEIGHTINGS}, "
                f"got {self.flow_loss_weighting!r}"
            )
        for name in ("depth_loss_weight", "depth_grad_loss_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Z3DTrainConfig.{name}: must be >= 0, got {getattr(self, name)!r}")
        if self.stage not in (1, 2):
            raise ValueError(f"Z3DTrainConfig.stage: must be 1 or 2, got {self.stage!r}")
        if self.calibration_samples < 1:
            raise ValueError(
                f"Z3DTrainConfig.calibration_samples: must be >= 1, got {self.calibration_samples}"
            )
        if self.effective_batch is not None and self.effective_batch < 1:
            raise ValueError(f"Z3DTrainConfig.effective_batch: must be >= 1, got {self.effective_batch}")
        if self.model.fill == "rendered":
            raise ValueError(
                "Z3DTrainConfig.model.fill: 'rendered' is an inference choice (the feature caches hold one "
                "rendered tap); train with a tap fill and set it on the trained model (z3d bundle --z3d-fill)"
            )


# -- presets ---------------------------------------------------------------------------------
def z3d_toy_stage1(*, token_dim: int = 192, num_taps: int = 4) -> Z3DTrainConfig:
    """Toy world, stage 1 (1 -> 1): DiT width = the toy backbone's token dim, 4 blocks, 4 heads.

    EMA 0.998 (half-life ≈ 350 steps) instead of 0.9995, so the exported average of a
    few-thousand-step run is not dominated by its first steps.
    """
    dit = replace(dit_tiny(token_dim, depth=4, num_heads=4), num_taps=num_taps)
    return Z3DTrainConfig(
        stage=1,
        model=Z3DConfig(backbone_arch="vggt_toy", dit=dit),
        data=Z3DDataConfig(num_sources=1, num_targets=1, resolution=(112, 112)),
        train=TrainConfig(
            steps=4000, batch_size=16, ema_decay=0.998, log_every=20, val_every=500, ckpt_every=500
        ),
    )


def z3d_toy_stage2(*, token_dim: int = 192, num_taps: int = 4) -> Z3DTrainConfig:
    """Toy world, stage 2 (2 -> 4), started from stage 1 (pass ``--init``)."""
    base = z3d_toy_stage1(token_dim=token_dim, num_taps=num_taps)
    return replace(
        base,
        stage=2,
        data=replace(base.data, num_sources=2, num_targets=4),
        train=replace(base.train, steps=4000, batch_size=4),
    )


def z3d_vggt1b_stage1(*, token_dim: int = 2048, num_taps: int = 4) -> Z3DTrainConfig:
    """VGGT-1B, stage 1: 1 -> 1 at 518², effective batch 128, 98k steps (supplement Tab. 2).

    AdamW (0.9, 0.95), lr 2e-4, no weight decay, warm-up 10 %, constant to 30 %, linear
    decay to 0; grad clip 1.0; EMA 0.9995; bf16 autocast; activation checkpointing.
    """
    if token_dim != 2048:
        raise ValueError(f"z3d_vggt1b_stage1: VGGT-1B tokens are 2048-d, the backbone has {token_dim}")
    dit = replace(dit_vggt_1b(), num_taps=num_taps, activation_checkpointing=True)
    return Z3DTrainConfig(
        stage=1,
        model=Z3DConfig(backbone_arch="vggt_1b", dit=dit),
        data=Z3DDataConfig(num_sources=1, num_targets=1, resolution=(518, 518)),
        train=TrainConfig(
            steps=98_000,
            batch_size=16,
            optim=OptimConfig(lr=2e-4, betas=(0.9, 0.95), weight_decay=0.0, grad_clip=1.0),
            ema_decay=0.9995,
            mixed_precision="auto",
            log_every=50,
            val_every=2000,
            ckpt_every=2000,
            num_workers=8,
        ),
        effective_batch=128,
        calibration_samples=256,
    )


def z3d_vggt1b_stage2(*, token_dim: int = 2048, num_taps: int = 4) -> Z3DTrainConfig:
    """VGGT-1B, stage 2: 2 -> 4, effective batch 32, 156k steps, from the stage-1 weights."""
    base = z3d_vggt1b_stage1(token_dim=token_dim, num_taps=num_taps)
    return replace(
        base,
        stage=2,
        data=replace(base.data, num_sources=2, num_targets=4),
        train=replace(base.train, steps=156_000, batch_size=4),
        effective_batch=32,
    )


Z3D_PRESETS = {
    "toy": {1: z3d_toy_stage1, 2: z3d_toy_stage2},
    "vggt1b": {1: z3d_vggt1b_stage1, 2: z3d_vggt1b_stage2},
}


# -- the trained module ----------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Z3DBatch:
    """A training batch: images (on-the-fly features) or cached tokens, plus cameras and scale.

    Shapes:
        cam_from_world_src0 [B, 4, 4]; cam_from_world_tgt [B, S_tgt, 4, 4]; depth_scale [B];
        source_images [B, S_src, 3, H, W]; target_images [B, S_tgt, 3, H, W];
        source_taps L x [B, S_src, P, C]; target_tokens [B, S_tgt, P, C];
        cam_from_world_src [B, S_src, 4, 4]; K_src [B, S_src, 3, 3]; K_tgt [B, S_tgt, 3, 3];
        source_depth [B, S_src, H, W] (the 3DFM's, from a feature cache); render_tokens
        [B, S_tgt, P, C] (``"rays_render"``'s, from a feature cache).
    """

    positions: tuple[int, ...]
    cam_from_world_src0: torch.Tensor
    cam_from_world_tgt: torch.Tensor
    depth_scale: torch.Tensor
    source_images: torch.Tensor | None = None
    target_images: torch.Tensor | None = None
    source_taps: tuple[torch.Tensor, ...] | None = None
    target_tokens: torch.Tensor | None = None
    grid: tuple[int, int] | None = None
    cam_from_world_src: torch.Tensor | None = None
    K_src: torch.Tensor | None = None
    K_tgt: torch.Tensor | None = None
    source_depth: torch.Tensor | None = None
    render_tokens: torch.Tensor | None = None


def decoded_log_depth_residual(
    model: Z3DModel,
    x0_hat: torch.Tensor,
    x0_tokens: torch.Tensor,
    *,
    grid: tuple[int, int],
    sources: Sequence[torch.Tensor],
    return_reference: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """log d̂ − log d: the frozen DPT head's depths of the estimated and of the true tokens.

    ``x0_hat`` is the clean estimate the prediction implies (standardised, with gradients);
    the reference is the head's depth of the true target tokens, what perfect tokens would
    give, so the residual measures the tokens in the units the evaluation scores. The gradient
    reaches the denoiser through the frozen head.

    Shapes:
        x0_hat [B, S_tgt, P, C] (standardised), x0_tokens [B, S_tgt, P, C] (raw), sources L x
        [B, S_src, P, C] -> [B, S_tgt, H, W] (with ``return_reference``, also log d [B, S_tgt, H, W]).
    """
    target_tap, num_taps = model.backbone.target_tap, len(model.backbone.tap_layers)

    def depth_of(tokens: torch.Tensor) -> torch.Tensor:
        taps = fill_taps(
            {target_tap: tokens}, num_taps=num_taps, fill=model.config.fill, source_taps=list(sources)
        )  # fmt: skip
        return model.backbone.decode_depth(taps, grid=grid).depth  # [B, S_tgt, H, W]

    with torch.no_grad():
        reference = depth_of(x0_tokens.float()).clamp(min=1e-6).log()
    estimate = depth_of(model.standardizer.denormalize(x0_hat)).clamp(min=1e-6).log()
    return (estimate - reference, reference) if return_reference else estimate - reference


def depth_l1(
    residual: torch.Tensor, invariance: str = "none", *, log_reference: torch.Tensor | None = None
) -> torch.Tensor:
    """The decoded-depth loss of a log-depth residual ``log d̂ − log d``, free of what the
    evaluation's per-view alignment removes.

    - ``"none"``: the mean absolute residual.
    - ``"scale"``: each view's residual less its median (the L1-optimal removal of a log offset,
      i.e. of a depth scale).
    - ``"affine"``: the mean absolute relative error ``|s d̂ + t − d| / d`` after each view's
      least-squares scale and shift (of the relative error, solved in closed form, with
      gradients through them): the evaluation's AbsRel but for its robust (IRLS) fit. Needs
      ``log_reference`` (``log d``).

    Shapes:
        residual [..., H, W], log_reference [..., H, W] -> [] (scalar).
    """
    if invariance == "none":
        return residual.abs().mean()
    flat = residual.flatten(-2)  # [..., H*W]
    if invariance == "scale":
        return (flat - flat.median(dim=-1, keepdim=True).values).abs().mean()
    if invariance != "affine":
        raise ValueError(f"depth_l1: invariance must be one of {DEPTH_LOSS_INVARIANCES}, got {invariance!r}")
    if log_reference is None:
        raise ValueError("depth_l1: invariance 'affine' needs log_reference")
    ratio = flat.exp()  # d̂ / d   [..., N]
    inv = (-log_reference.flatten(-2)).exp()  # 1 / d   [..., N]
    # min over (s, t) of sum (s * ratio + t * inv - 1)^2: the 2x2 normal equations, a small ridge.
    a, b, c = (ratio * ratio).sum(-1), (ratio * inv).sum(-1), (inv * inv).sum(-1)  # [...]
    p, q = ratio.sum(-1), inv.sum(-1)
    ridge = 1e-6 * (a + c)
    det = (a + ridge) * (c + ridge) - b * b
    scale = ((c + ridge) * p - b * q) / det
    shift = ((a + ridge) * q - b * p) / det
    return (scale[..., None] * ratio + shift[..., None] * inv - 1.0).abs().mean()


class Z3DTrainModule(nn.Module):
    """The trainable part of a :class:`Z3DModel` (denoiser + standardiser) with its flow loss.

    ``forward`` goes through this module so that DDP sees every training forward.
    """

    def __init__(
        self,
        model: Z3DModel,
        *,
        depth_loss_weight: float = 0.0,
        depth_grad_loss_weight: float = 0.0,
        flow_loss_weighting: str = "velocity",
        depth_loss_invariance: str = "none",
    ) -> None:
        super().__init__()
        self.flow_loss_weighting = flow_loss_weighting
        self.depth_loss_invariance = depth_loss_invariance
        self.denoiser = model.denoiser
        self.standardizer = model.standardizer
        self._outside = Outside(model)
        self.depth_loss_weight = float(depth_loss_weight)
        self.depth_grad_loss_weight = float(depth_grad_loss_weight)

    @property
    def z3d(self) -> Z3DModel:
        return self._outside.module

    def forward(self, batch: Z3DBatch, generators: list[torch.Generator]) -> torch.Tensor:
        """The flow loss of one batch (one generator per sample), plus the decoded-depth terms."""
        z3d, device = self.z3d, self.standardizer.mean.device
        if batch.source_taps is None:
            backbone = z3d.backbone
            if next(backbone.parameters()).device != device:
                backbone.to(device)
            taps, tokens, grid = encode_features(
                backbone, batch.source_images.to(device), batch.target_images.to(device)
            )
        else:
            taps = tuple(t.to(device) for t in batch.source_taps)
            tokens, grid = batch.target_tokens.to(device), batch.grid
        pose12 = relative_pose12(
            batch.cam_from_world_src0.to(device),
            batch.cam_from_world_tgt.to(device),
            batch.depth_scale.to(device),
        )  # [B, S_tgt, 12]
        tgt_geo, src_geo = self._camera_geometry(batch, taps, grid)
        with_depth = self.depth_loss_weight > 0 or self.depth_grad_loss_weight > 0
        out = z3d.flow_loss(
            list(taps), tokens, pose12, grid=grid, generators=generators,
            target_geometry=None if tgt_geo is None else tgt_geo.to(device),
            source_geometry=None if src_geo is None else src_geo.to(device),
            return_x0=with_depth, weighting=self.flow_loss_weighting,
        )  # fmt: skip
        if not with_depth:
            return out
        flow_mse, x0_hat, _ = out
        residual, log_reference = decoded_log_depth_residual(
            z3d, x0_hat, tokens, grid=grid, sources=taps, return_reference=True
        )  # [B, S_tgt, H, W] each
        loss = flow_mse
        if self.depth_loss_weight > 0:
            l1 = depth_l1(residual, self.depth_loss_invariance, log_reference=log_reference)
            loss = loss + self.depth_loss_weight * l1
        if self.depth_grad_loss_weight > 0:
            loss = loss + self.depth_grad_loss_weight * multiscale_gradient_l1(residual)
        return loss

    def _camera_geometry(self, batch: Z3DBatch, taps, grid):
        """The per-token camera features of the run's conditioning (none for ``pose12``)."""
        z3d = self.z3d
        conditioning = z3d.config.dit.camera_conditioning
        if conditioning == "pose12":
            return None, None
        if conditioning == "rays_render" and batch.source_taps is not None and batch.render_tokens is None:
            raise ValueError(
                "camera_conditioning='rays_render' needs the rendered views' tokens: a feature cache "
                "written with `z3d features --render-tokens` (or on-the-fly samples)"
            )
        if batch.K_src is None or batch.K_tgt is None or batch.cam_from_world_src is None:
            raise ValueError(
                f"camera_conditioning={conditioning!r} needs intrinsics: a feature cache of format 2 "
                "(rerun `z3d features`) or on-the-fly samples"
            )
        source_depth = batch.source_depth
        if conditioning in ("rays_prior", "rays_warp", "rays_render") and source_depth is None:
            source_depth = z3d.backbone.decode_depth(list(taps), grid=grid).depth.float()  # [B, S_src, H, W]
        return z3d.camera_geometry(
            cam_from_world_src=batch.cam_from_world_src.cpu(), K_src=batch.K_src.cpu(),
            cam_from_world_tgt=batch.cam_from_world_tgt.cpu(), K_tgt=batch.K_tgt.cpu(),
            pose_scale=batch.depth_scale.cpu(), grid=grid,
            source_depth=None if source_depth is None else source_depth.cpu(),
            source_taps=[t.cpu() for t in taps],
            source_images=batch.source_images, render_tokens=batch.render_tokens,
        )  # fmt: skip


# -- the task ---------------------------------------------------------------------------------
class Z3DTask(FrozenBackboneTask):
    """:class:`~z3d.train.loop.TrainTask` of Z3D.

    Args:
        config: the run's configuration.
        backbone, calibrate, device: see :class:`~z3d.train.frozen_backbone.FrozenBackboneTask`.
    """

    config: Z3DTrainConfig

    @staticmethod
    def check_config(config: Z3DTrainConfig) -> None:
        if config.data.features is None and not config.data.root:
            raise ValueError("data.root: no dataset directory given (pass --data DIR, or data.features)")

    # -- pieces ----------------------------------------------------------------------------
    def backbone_info(self) -> dict[str, Any]:
        """What identifies the backbone (arch + config; checked against a feature cache)."""
        backbone = self.load_backbone()
        return {"arch": self.config.model.backbone_arch, "config": config_to_dict(backbone.config)}

    def _feature_cache(self, directory: str) -> FeatureCache:
        cache, d = FeatureCache(directory), self.config.data
        where = f"{directory}: feature cache"
        if (cache.num_sources, cache.num_targets) != (d.num_sources, d.num_targets):
            raise ValueError(
                f"{where} is {cache.num_sources}to{cache.num_targets}, data is {d.num_sources}to{d.num_targets}"
            )
        if d.resolution is not None and tuple(cache.index.get("image_size", ())) != tuple(d.resolution):
            raise ValueError(
                f"{where} holds {cache.index.get('image_size')} images, data.resolution is {d.resolution}"
            )
        info = self.backbone_info()
        if cache.backbone_info.get("config") != info["config"]:
            raise ValueError(f"{where} was written with a different backbone than {self.config.backbone}")
        return cache

    # -- TrainTask -------------------------------------------------------------------------
    def build_model(self) -> Z3DTrainModule:
        cfg = self.config
        backbone = self.load_backbone()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.train.seed)  # the init is part of the run's seed
            model = Z3DModel(cfg.model, backbone)
        has_init = bool(cfg.init)
        if has_init:
            from z3d.pipeline import WEIGHTS_NAME, load_z3d_weights, read_pipeline_config

            init_dir = resolve_model_dir(cfg.init)  # type: ignore[arg-type]
            init_config, _, _ = read_pipeline_config(init_dir)
            if init_config.dit != cfg.model.dit:
                raise ValueError(f"init: {init_dir} has a different DiT config than this run's model.dit")
            load_z3d_weights(model, init_dir / WEIGHTS_NAME)
        if self._calibrate_enabled and (not has_init or cfg.recalibrate_on_init):
            self.calibrate(model)
        return Z3DTrainModule(
            model,
            depth_loss_weight=cfg.depth_loss_weight,
            depth_grad_loss_weight=cfg.depth_grad_loss_weight,
            flow_loss_weighting=cfg.flow_loss_weighting,
            depth_loss_invariance=cfg.depth_loss_invariance,
        )

    def train_dataset(self) -> Dataset:
        if self._train_set is None:
            d = self.config.data
            if d.extra_features and not d.features:
                raise ValueError("data.extra_features: needs data.features (the first feature cache)")
            if d.features:
                caches = [self._feature_cache(x) for x in (d.features, *d.extra_features)]
                self._train_set = caches[0] if len(caches) == 1 else FeatureCaches(caches)
            else:
                self._train_set = scene_dataset(d, d.split)
        return self._train_set

    def val_dataset(self) -> Dataset | None:
        d = self.config.data
        if d.features:
            return self._feature_cache(d.val_features) if d.val_features else None
        return val_scene_dataset(d)

    def collate(self, items: list[tuple[Any, int]]) -> Z3DBatch:
        positions = tuple(int(p) for _, p in items)
        first = items[0][0]
        if isinstance(first, CachedFeatures):
            feats: list[CachedFeatures] = [it for it, _ in items]
            return Z3DBatch(
                positions=positions,
                cam_from_world_src0=torch.stack([f.cam_from_world_src[0] for f in feats]),  # [B, 4, 4]
                cam_from_world_tgt=torch.stack([f.cam_from_world_tgt for f in feats]),  # [B, S_tgt, 4, 4]
                depth_scale=torch.stack([f.depth_scale for f in feats]),  # [B]
                source_taps=tuple(
                    torch.stack([f.source_taps[k] for f in feats]) for k in range(len(first.source_taps))
                ),  # L x [B, S_src, P, C]
                target_tokens=torch.stack([f.target_tokens for f in feats]),  # [B, S_tgt, P, C]
                grid=first.grid,
                cam_from_world_src=torch.stack([f.cam_from_world_src for f in feats]),  # [B, S_src, 4, 4]
                K_src=None if first.K_src is None else torch.stack([f.K_src for f in feats]),
                K_tgt=None if first.K_tgt is None else torch.stack([f.K_tgt for f in feats]),
                source_depth=(
                    None if first.source_depth is None else torch.stack([f.source_depth for f in feats])
                ),  # [B, S_src, H, W]
                render_tokens=(
                    None if first.render_tokens is None else torch.stack([f.render_tokens for f in feats])
                ),  # [B, S_tgt, P, C]
            )
        from z3d.data.sample import collate

        sample = collate([it for it, _ in items])
        src, tgt = sample.sources, sample.targets
        return Z3DBatch(
            positions=positions,
            cam_from_world_src0=src.cam_from_world[:, 0],
            cam_from_world_tgt=tgt.cam_from_world,
            depth_scale=source0_depth_scale(src.depth, src.valid),  # GT scale in training (DECISIONS §5)
            source_images=src.images,
            target_images=tgt.images,
            cam_from_world_src=src.cam_from_world,
            K_src=src.K,
            K_tgt=tgt.K,
        )

    def loss(
        self, model: nn.Module, batch: Z3DBatch, *, seed: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        generators = [sample_generator(seed, p) for p in batch.positions]
        loss = model(batch, generators)
        return loss, {"flow_mse": loss.detach()}

    def export(self, model: nn.Module, directory: Path) -> None:
        """Save the (EMA) weights as a :class:`~z3d.pipeline.Z3DPipeline` directory."""
        from z3d.pipeline import PreprocessConfig, Z3DPipeline

        trained: Z3DTrainModule = unwrap_model(model)  # type: ignore[assignment]
        backbone = self.load_backbone()
        with torch.random.fork_rng(devices=[]):
            final = Z3DModel(self.config.model, backbone)
        final.denoiser.load_state_dict(trained.denoiser.state_dict())
        final.standardizer.load_state_dict(trained.standardizer.state_dict())
        resolution = self.config.data.resolution
        target_size = resolution[1] if resolution else _backbone_image_size(backbone)
        metadata = {"training": {"stage": self.config.stage, "config": config_to_dict(self.config)}}
        pipeline = Z3DPipeline(
            final.cpu(), preprocess=PreprocessConfig(mode="crop", target_size=target_size), metadata=metadata
        )
        pipeline.save_pretrained(directory)

    # -- calibration -------------------------------------------------------------------------
    @torch.no_grad()
    def calibrate(self, model: Z3DModel) -> None:
        """Standardiser statistics from the target tokens of ``calibration_samples`` training samples.

        The samples are the first ones of a seeded permutation of the training set, the same
        in every process; tokens are computed in the precision training will use.
        """
        from z3d.data.sample import collate
        from z3d.utils.runtime import bf16_supported

        dataset = self.train_dataset()
        count = min(self.config.calibration_samples, len(dataset))  # type: ignore[arg-type]
        order = np.random.default_rng((self.config.train.seed, 7)).permutation(len(dataset))[:count]  # type: ignore[arg-type]
        if isinstance(dataset, (FeatureCache, FeatureCaches)):
            model.standardizer.calibrate(dataset.target_tokens(order.tolist()))
            return
        device = self.device
        precision = self.config.train.mixed_precision
        use_bf16 = precision == "bf16" or (precision == "auto" and bf16_supported(device))
        backbone = model.backbone.to(device)
        batches, chunk = [], 8
        for start in range(0, count, chunk):
            sample = collate([dataset[int(i)] for i in order[start : start + chunk]])
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
                _, tokens, _ = encode_features(
                    backbone, sample.sources.images.to(device), sample.targets.images.to(device)
                )
            batches.append(tokens.cpu())
        model.standardizer.calibrate(batches)


def _backbone_image_size(backbone: nn.Module) -> int:
    """The backbone's native image size (VGGT-family: the DINOv2 ``img_size``)."""
    try:
        return int(backbone.config.aggregator.image_encoder.img_size)  # type: ignore[union-attr]
    except AttributeError as err:
        raise ValueError(
            f"{type(backbone).__name__}: cannot read its image size; set data.resolution"
        ) from err


# -- running ----------------------------------------------------------------------------------
def resolve_train_config(config: Z3DTrainConfig, *, num_processes: int) -> TrainConfig:
    """The loop's settings, with ``grad_accum`` derived from ``effective_batch`` when set."""
    tc = config.train
    if config.effective_batch is None:
        return tc
    per_step = tc.batch_size * num_processes
    if config.effective_batch % per_step:
        raise ValueError(
            f"effective_batch {config.effective_batch} is not a multiple of train.batch_size {tc.batch_size} "
            f"x {num_processes} processes; set train.batch_size (--set train.batch_size=N)"
        )
    return replace(tc, grad_accum=config.effective_batch // per_step)


def run_z3d_training(
    config: Z3DTrainConfig,
    *,
    out_dir: str | Path,
    resume: bool = False,
    cpu: bool | None = None,
    backbone: nn.Module | None = None,
    on_step: Callable[[int, float], None] | None = None,
) -> TrainResult:
    """Write the run's ``run_config.json``, then train; ``--resume`` requires the same config.

    Args:
        config: the run.
        out_dir: the run directory (checkpoints, logs, ``history.jsonl``, ``model/``).
        resume: continue from the latest checkpoint in ``out_dir``.
        cpu: force the CPU even when a GPU is present.
        backbone: an already built 3DFM (tests).
        on_step: ``(step, loss)`` callback (tests).
    """
    from z3d.utils.config import load_config, save_config

    out_dir = Path(out_dir)
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    train_config = resolve_train_config(config, num_processes=world_size)
    config_path = out_dir / RUN_CONFIG_NAME
    has_checkpoint = resume and bool(list_checkpoints(out_dir))
    if resume and config_path.is_file():
        previous = load_config(Z3DTrainConfig, config_path)
        if previous != config:
            raise ValueError(f"{config_path}: --resume with a different configuration than the run's own")
    if int(os.environ.get("RANK", "0")) == 0:
        save_config(config, config_path)
    task = Z3DTask(config, backbone=backbone, calibrate=not has_checkpoint, device="cpu" if cpu else None)
    return train(task, train_config, out_dir=out_dir, resume=resume, cpu=cpu, on_step=on_step)
