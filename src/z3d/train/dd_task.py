"""Training the Depth Diffusion baseline with the shared loop (DECISIONS §10).

Per batch: the frozen 3DFM predicts the source depth (sources alone) and the target depth
(targets after the sources), both as log-ratio patches (:mod:`z3d.baselines.depth_diffusion`);
the target poses relative to source 0 are scaled by the GT median depth of source 0, as in
Z3D; one generator per sample (``sample_generator(seed, stream_position)``) draws σ and ε.

The structure follows :mod:`z3d.train.z3d_task`: only the denoiser and the standardiser are
in the trained module's ``state_dict`` (checkpoints, EMA and DDP never carry the 3DFM), the
standardiser is calibrated on a seeded set of training samples before training, and stage 2
(2 -> 4) starts from the stage-1 weights (``init``). The 3DFM outputs depend only on the
views of a sample, so by default they are cached in memory per ``(dataset, scene, source
views, target views)``: after the first epoch a step costs only the denoiser.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from z3d.baselines.depth_diffusion import (
    WEIGHTS_NAME,
    DepthDiffusionConfig,
    DepthDiffusionModel,
    dd_dit_config,
    read_model_dir,
    save_model_dir,
)
from z3d.data.sample import Z3DSample, collate
from z3d.model import relative_pose12, source_depth_scale
from z3d.train.frozen_backbone import FrozenBackboneTask, Outside, scene_dataset, val_scene_dataset
from z3d.train.loop import TrainConfig, unwrap_model
from z3d.train.sampler import sample_generator
from z3d.utils.io import resolve_model_dir
from z3d.utils.runtime import bf16_supported

log = logging.getLogger(__name__)

__all__ = [
    "DD_PRESETS",
    "BaselineDataConfig",
    "DDTask",
    "DDTrainConfig",
    "DDTrainModule",
    "dd_toy",
    "dd_toy_2to4",
]


# -- data (shared with the LVSM task) --------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class BaselineDataConfig:
    """Where a baseline's training samples come from (the fields of ``Z3DDataConfig`` it uses).

    Attributes:
        root: dataset root holding ``<split>/<scene>/`` (``--data``).
        split: split of the training samples.
        val_split: split of the validation loss; skipped when absent on disk.
        num_sources: source views per sample.
        num_targets: target views per sample.
        sequence_key: mined sequences to draw from (``"1to1:high"``); None: the setting's.
        overlap_range: co-visibility band of the targets (see ``SceneDataset``).
        resolution: ``(H, W)`` the views are resized to; None keeps the stored size.
        length: items per epoch (None: one per mined sequence).
        seed: seed of the per-item generators.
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


def collate_positioned(items: list[tuple[Z3DSample, int]]) -> dict[str, Any]:
    """Batch ``(sample, stream_position)`` pairs: ``{"sample": batched Z3DSample, "positions": (...)}``."""
    return {"sample": collate([item for item, _ in items]), "positions": tuple(int(p) for _, p in items)}


def use_bf16(train: TrainConfig, device: torch.device) -> bool:
    """Whether the loop's autocast runs bf16 on ``device`` (calibration matches training)."""
    return train.mixed_precision == "bf16" or (train.mixed_precision == "auto" and bf16_supported(device))


# -- config ----------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class DDTrainConfig:
    """Everything a Depth Diffusion run needs (saved as the run's ``run_config.json``).

    Attributes:
        model: the DD model.
        data: the training / validation samples.
        train: the loop's settings.
        backbone: z3d directory of the frozen 3DFM (``--backbone``).
        init: a DD model directory (or a run directory with ``model/``) whose weights and
            statistics start this run (stage 2 from stage 1).
        calibration_samples: training samples whose target patches set the standardiser.
        cache_backbone_outputs: keep the 3DFM's patches per sample in memory.
    """

    model: DepthDiffusionConfig
    data: BaselineDataConfig = field(default_factory=BaselineDataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    backbone: str | None = None
    init: str | None = None
    calibration_samples: int = 64
    cache_backbone_outputs: bool = True

    def __post_init__(self) -> None:
        if self.calibration_samples < 1:
            raise ValueError(
                f"DDTrainConfig.calibration_samples: must be >= 1, got {self.calibration_samples}"
            )


# -- the trained module ----------------------------------------------------------------------
class DDTrainModule(nn.Module):
    """The trainable part of a :class:`DepthDiffusionModel` (denoiser + standardiser).

    ``forward`` is the flow loss, so that DDP sees every training forward; the 3DFM is
    reached through :attr:`dd` and stays out of checkpoints and EMA.
    """

    def __init__(self, model: DepthDiffusionModel) -> None:
        super().__init__()
        self.denoiser = model.denoiser
        self.standardizer = model.standardizer
        self._outside = Outside(model)

    @property
    def dd(self) -> DepthDiffusionModel:
        return self._outside.module

    def forward(
        self,
        taps: list[torch.Tensor],
        x0_patches: torch.Tensor,
        pose12: torch.Tensor,
        *,
        grid: tuple[int, int],
        generators: list[torch.Generator],
        target_geometry: torch.Tensor | None = None,
        source_geometry: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Velocity MSE of one batch (see :meth:`DepthDiffusionModel.flow_loss`)."""
        return self.dd.flow_loss(
            taps, x0_patches, pose12, grid=grid, generators=generators,
            target_geometry=target_geometry, source_geometry=source_geometry,
        )  # fmt: skip


def _sample_key(meta: dict[str, Any]) -> tuple:
    return (meta.get("dataset"), meta.get("scene"), tuple(meta["source_idx"]), tuple(meta["target_idx"]))


# -- the task --------------------------------------------------------------------------------
class DDTask(FrozenBackboneTask):
    """:class:`~z3d.train.loop.TrainTask` of the Depth Diffusion baseline.

    Args:
        config: the run's configuration.
        backbone, calibrate, device: see :class:`~z3d.train.frozen_backbone.FrozenBackboneTask`.
    """

    config: DDTrainConfig

    def __init__(self, config: DDTrainConfig, **kwargs: Any) -> None:
        super().__init__(config, **kwargs)
        self._cache: dict[tuple, tuple[torch.Tensor, ...]] = {}  # 3DFM patches per sample

    @staticmethod
    def check_config(config: DDTrainConfig) -> None:
        if not config.data.root:
            raise ValueError("data.root: no dataset directory given (pass --data DIR)")

    # -- TrainTask -------------------------------------------------------------------------
    def build_model(self) -> DDTrainModule:
        cfg = self.config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.train.seed)  # the init is part of the run's seed
            model = DepthDiffusionModel(cfg.model, self.load_backbone())
        if cfg.init:
            self._load_init(model, resolve_model_dir(cfg.init))
        elif self._calibrate_enabled:
            self.calibrate(model)
        return DDTrainModule(model)

    def train_dataset(self) -> Dataset:
        if self._train_set is None:
            self._train_set = scene_dataset(self.config.data, self.config.data.split)
        return self._train_set

    def val_dataset(self) -> Dataset | None:
        return val_scene_dataset(self.config.data)

    def collate(self, items: list[tuple[Z3DSample, int]]) -> dict[str, Any]:
        return collate_positioned(items)

    def loss(
        self, model: nn.Module, batch: dict[str, Any], *, seed: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        dd: DepthDiffusionModel = unwrap_model(model).dd
        sample: Z3DSample = batch["sample"]
        src, tgt = sample.sources, sample.targets
        device = dd.standardizer.mean.device
        taps, x0, render = self.patches(dd, sample, device)
        scale = source_depth_scale(src.depth, src.valid).to(device)  # GT scale in training (DECISIONS §5)
        pose12 = relative_pose12(src.cam_from_world[:, 0].to(device), tgt.cam_from_world.to(device), scale)
        generators = [sample_generator(seed, p) for p in batch["positions"]]
        p = dd.config.patch_size
        grid = (src.images.shape[-2] // p, src.images.shape[-1] // p)
        tgt_geo, src_geo = dd.camera_geometry(
            cam_from_world_src=src.cam_from_world, K_src=src.K, cam_from_world_tgt=tgt.cam_from_world,
            K_tgt=tgt.K, pose_scale=scale, grid=grid, source_taps=taps, render_patches=render,
        )  # fmt: skip  # (None, None) for pose12
        loss = model(
            taps, x0, pose12, grid=grid, generators=generators, target_geometry=tgt_geo, source_geometry=src_geo
        )  # fmt: skip
        return loss, {"flow_mse": loss.detach()}

    def export(self, model: nn.Module, directory: Path) -> None:
        """Save the (EMA) denoiser and statistics; loadable with ``load_depth_diffusion``."""
        trained: DDTrainModule = unwrap_model(model)  # type: ignore[assignment]
        save_model_dir(
            directory,
            arch="depth_diffusion",
            config=self.config.model,
            state_dict=trained.state_dict(),
            extra={"backbone": self.config.backbone},
        )

    # -- 3DFM patches ----------------------------------------------------------------------
    @torch.no_grad()
    def _compute(
        self, dd: DepthDiffusionModel, sample: Z3DSample, device: torch.device
    ) -> tuple[torch.Tensor, ...]:
        """``(*source taps, x0)`` of a batch, straight from the 3DFM (``"rays_render"``: then the
        rendered views' depth patches, :meth:`DepthDiffusionModel.render_targets`)."""
        if next(dd.backbone.parameters()).device != device:
            dd.backbone.to(device)
        src, tgt = sample.sources, sample.targets
        src_images = src.images.to(device)
        condition = dd.encode_sources(src_images)
        x0 = dd.encode_targets(src_images, tgt.images.to(device))
        parts = (*(t.float() for t in condition.taps), x0.float())
        if dd.config.dit.camera_conditioning == "rays_render":
            render = dd.render_targets(
                src_images, condition.depth, K_src=src.K, cam_from_world_src=src.cam_from_world, K_tgt=tgt.K,
                cam_from_world_tgt=tgt.cam_from_world, pose_scale=source_depth_scale(src.depth, src.valid),
            )  # fmt: skip  # the rendering's poses scaled as in training (GT scale)
            parts = (*parts, render.float())
        return parts

    def patches(
        self, dd: DepthDiffusionModel, sample: Z3DSample, device: torch.device
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor | None]:
        """Source taps ``L x [B, S_src, P, p²]``, clean target patches ``[B, S_tgt, P, p²]`` and the
        rendered views' depth patches ``[B, S_tgt, P, p²]`` (``"rays_render"``, else None) of a batch."""
        if not self.config.cache_backbone_outputs:
            parts = list(self._compute(dd, sample, device))
        else:
            keys = [_sample_key(m) for m in sample.meta]
            missing = [i for i, k in enumerate(keys) if k not in self._cache]
            if missing:
                outputs = self._compute(dd, _select(sample, missing), device)
                for j, i in enumerate(missing):
                    self._cache[keys[i]] = tuple(t[j].cpu() for t in outputs)
            num_parts = len(self._cache[keys[0]])
            parts = [torch.stack([self._cache[k][n] for k in keys]).to(device) for n in range(num_parts)]
        num_taps = dd.config.dit.num_taps
        render = parts[num_taps + 1] if len(parts) > num_taps + 1 else None
        return parts[:num_taps], parts[num_taps], render

    @torch.no_grad()
    def calibrate(self, dd: DepthDiffusionModel) -> None:
        """Standardiser statistics from the target patches of ``calibration_samples`` training samples.

        The samples are the first ones of a seeded permutation of the training set, computed
        in the precision training will use.
        """
        dataset = self.train_dataset()
        count = min(self.config.calibration_samples, len(dataset))  # type: ignore[arg-type]
        order = np.random.default_rng((self.config.train.seed, 7)).permutation(len(dataset))[:count]  # type: ignore[arg-type]
        device = self.device
        batches, chunk = [], 8
        for start in range(0, count, chunk):
            sample = collate([dataset[int(i)] for i in order[start : start + chunk]])
            with torch.autocast(
                device.type, dtype=torch.bfloat16, enabled=use_bf16(self.config.train, device)
            ):
                batches.append(self.patches(dd, sample, device)[1].cpu())
        dd.standardizer.calibrate(batches)

    def _load_init(self, dd: DepthDiffusionModel, directory: Path) -> None:
        from z3d.backbones.checkpoint import load_state_dict_into

        config, state, _ = read_model_dir(directory, arch="depth_diffusion", config_cls=DepthDiffusionConfig)
        if config.dit != dd.config.dit or config.condition != dd.config.condition:
            raise ValueError(f"init: {directory} has a different DiT or condition than this run's model")
        target = nn.ModuleDict({"denoiser": dd.denoiser, "standardizer": dd.standardizer})
        load_state_dict_into(target, state, source=str(directory / WEIGHTS_NAME))


def _select(sample: Z3DSample, rows: list[int]) -> Z3DSample:
    """Rows ``rows`` of a batched sample."""
    idx = torch.as_tensor(rows)

    def pick(views):
        return replace(
            views,
            images=views.images[idx],
            depth=views.depth[idx],
            valid=views.valid[idx],
            K=views.K[idx],
            cam_from_world=views.cam_from_world[idx],
            ldi=None if views.ldi is None else views.ldi[idx],
        )

    meta = tuple(sample.meta[i] for i in rows)
    return Z3DSample(sources=pick(sample.sources), targets=pick(sample.targets), meta=meta)


# -- presets ---------------------------------------------------------------------------------
def dd_toy(*, token_dim: int = 192) -> DDTrainConfig:
    """DD on the toy world, stage 1 (1 -> 1).

    The DiT is Z3D's toy denoiser (``z3d_toy_stage1``: width = the toy backbone's token dim,
    4 blocks, 4 heads) fed 196-channel depth patches; EMA 0.998 as Z3D's toy presets.
    Sized for well under 45 min on 2 CPU cores (see docs/training.md for the throughput).
    """
    return DDTrainConfig(
        model=DepthDiffusionConfig(
            backbone_arch="vggt_toy", dit=dd_dit_config(width=token_dim, depth=4, num_heads=4)
        ),
        data=BaselineDataConfig(num_sources=1, num_targets=1, resolution=(112, 112)),
        train=TrainConfig(
            steps=4000, batch_size=16, ema_decay=0.998, log_every=20, val_every=500, ckpt_every=500
        ),
    )


def dd_toy_2to4(*, token_dim: int = 192) -> DDTrainConfig:
    """DD on the toy world, stage 2 (2 -> 4), started from stage 1 (set ``init``)."""
    base = dd_toy(token_dim=token_dim)
    return replace(
        base,
        data=replace(base.data, num_sources=2, num_targets=4),
        train=replace(base.train, steps=4000, batch_size=4),
    )


DD_PRESETS = {"dd_toy": dd_toy, "dd_toy_2to4": dd_toy_2to4}
