"""Training and scoring the LDI probe (paper §3.1): the shared loop's task and the table runner.

:class:`LDIProbeTask` plugs the probe into :func:`z3d.train.loop.train` (only the head's last
1x1 conv is trainable, so the optimiser sees nothing else). :func:`run_ldi_probe` is what
``z3d probe ldi`` runs: train, compute the average-LDI baseline on the training split, score
the probe, its initialisation (the backbone's depth in every layer) and both baselines on the
evaluation split, and write the table. Definitions: :mod:`z3d.probes.ldi`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from z3d.data.sample import Z3DSample, collate
from z3d.probes.ldi import (
    AVERAGE_KINDS,
    AverageLDI,
    LDIHead,
    LDIHeadConfig,
    LDIProbe,
    LDIProbeConfig,
    LDIScores,
    average_ldi,
    depth_head_of,
    encode_taps,
    ldi_loss,
    ldi_table_markdown,
    ldi_view_metrics,
    probe_views,
)
from z3d.train.loop import TrainConfig, unwrap_model
from z3d.train.optim import OptimConfig
from z3d.utils.io import read_json_object

LDI_ARCH = "ldi_probe"


# -- the training task --------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class LDIDataConfig:
    """Which samples the probe trains and is scored on.

    Attributes:
        root: dataset root holding ``<split>/<scene>/`` with ``ldi.npy`` (set by ``--data``).
        train_split / eval_split: splits the probe is trained / scored on.
        num_sources / num_targets: views per sample (all of them are probed).
        sequence_key: mined sequences to draw from; None: the setting's, or on-the-fly.
        overlap_range: co-visibility band of the targets (see ``SceneDataset``); None: any.
        resolution: ``(H, W)``; None keeps the stored size.
        length: items per epoch of the training set (None: one per mined sequence).
        max_baseline_samples / max_eval_samples: evenly spaced items used (None: all).
        eval_batch_size: samples per evaluation batch.
        seed: seed of the per-item generators.
    """

    root: str = ""
    train_split: str = "train"
    eval_split: str = "test"
    num_sources: int = 1
    num_targets: int = 1
    sequence_key: str | None = None
    overlap_range: tuple[float, float] | None = None
    resolution: tuple[int, int] | None = None
    length: int | None = None
    max_baseline_samples: int | None = 2000
    max_eval_samples: int | None = 400
    eval_batch_size: int = 4
    seed: int = 0


def _probe_train_config() -> TrainConfig:
    # A linear probe converges in a few hundred steps; no EMA (decay 0): the last weights are scored.
    return TrainConfig(
        steps=300,
        batch_size=4,
        ema_decay=0.0,
        optim=OptimConfig(lr=1e-3, warmup_frac=0.05, constant_until_frac=0.5),
        log_every=10,
        val_every=0,
        ckpt_every=0,
    )


@dataclass(frozen=True, kw_only=True)
class LDIProbeTaskConfig:
    """Everything an LDI probe run needs; ``backbone`` is a z3d backbone directory."""

    probe: LDIProbeConfig = LDIProbeConfig()
    data: LDIDataConfig = LDIDataConfig()
    train: TrainConfig = field(default_factory=_probe_train_config)
    backbone: str | None = None


def ldi_dataset(config: LDIDataConfig, split: str) -> Dataset:
    """A :class:`~z3d.data.dataset.SceneDataset` of ``split`` with LDI."""
    from z3d.train.frozen_backbone import scene_dataset

    return scene_dataset(config, split, load_ldi=True)


def load_probe_backbone(path: str | None) -> nn.Module:
    """The frozen 3DFM from a z3d backbone directory."""
    from z3d.backbones.checkpoint import load_backbone

    if not path:
        raise ValueError("backbone: no 3DFM checkpoint directory given (pass --backbone DIR)")
    return load_backbone(path).eval().requires_grad_(False)


class LDIProbeTask:
    """:class:`~z3d.train.loop.TrainTask` training the probe's last layer.

    Args:
        config: the run's configuration.
        backbone: an already built 3DFM (tests, the runner); default: loaded from ``config.backbone``.
    """

    def __init__(self, config: LDIProbeTaskConfig, *, backbone: nn.Module | None = None) -> None:
        self.config = config
        self._backbone = backbone

    def build_model(self) -> LDIProbe:
        backbone = self._backbone if self._backbone is not None else load_probe_backbone(self.config.backbone)
        head = LDIHead.from_depth_head(depth_head_of(backbone), num_layers=self.config.probe.num_layers)
        return LDIProbe(backbone, head)

    def train_dataset(self) -> Dataset:
        return ldi_dataset(self.config.data, self.config.data.train_split)

    def val_dataset(self) -> Dataset | None:
        return None  # the probe is scored by run_ldi_probe on the eval split

    def collate(self, items: list[tuple[Z3DSample, int]]) -> dict[str, Any]:
        return {"sample": collate([item for item, _ in items]), "positions": [pos for _, pos in items]}

    def loss(
        self, model: nn.Module, batch: dict[str, Any], *, seed: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        images, gt_ldi, _ = probe_views(batch["sample"], num_layers=self.config.probe.num_layers)
        device = next(model.parameters()).device
        pred = model(images.to(device))
        return ldi_loss(pred, gt_ldi.to(device), config=self.config.probe)

    def export(self, model: nn.Module, directory: Path) -> None:
        save_ldi_head(unwrap_model(model).head, directory, backbone_dir=self.config.backbone)


def save_ldi_head(head: LDIHead, directory: str | Path, *, backbone_dir: str | None = None) -> Path:
    """Write ``config.json`` + ``model.safetensors`` of a probe head, atomically."""
    from safetensors.torch import save_file

    from z3d.utils.config import config_to_dict
    from z3d.utils.io import atomic_dir

    directory = Path(directory)
    with atomic_dir(directory) as tmp:
        state = {k: v.detach().contiguous().cpu() for k, v in head.state_dict().items()}
        save_file(state, str(tmp / "model.safetensors"), metadata={"arch": LDI_ARCH, "format": "z3d"})
        payload = {"arch": LDI_ARCH, "config": config_to_dict(head.config), "backbone": backbone_dir}
        (tmp / "config.json").write_text(json.dumps(payload, indent=2) + "\n")
    return directory


def load_ldi_head(directory: str | Path) -> LDIHead:
    """Strictly load a head written by :func:`save_ldi_head`."""
    from z3d.backbones.checkpoint import load_state_dict_into, read_state_dict
    from z3d.utils.config import config_from_dict

    path = Path(directory) / "config.json"
    payload = read_json_object(path)
    if payload.get("arch") != LDI_ARCH or "config" not in payload:
        raise ValueError(f"{path}: field 'arch' is {payload.get('arch')!r}, expected {LDI_ARCH!r}")
    head = LDIHead(config_from_dict(LDIHeadConfig, payload["config"], where=f"{path}:config"))
    weights = Path(directory) / "model.safetensors"
    load_state_dict_into(head, read_state_dict(weights), source=str(weights))
    return head.eval()


# -- scoring ------------------------------------------------------------------------------
def spread_indices(num_items: int, max_count: int | None) -> list[int]:
    """``max_count`` evenly spaced indices of ``range(num_items)`` (all of them for None)."""
    if max_count is None or max_count >= num_items:
        return list(range(num_items))
    if max_count < 1:
        raise ValueError(f"max_count: must be >= 1, got {max_count}")
    return sorted({int(i) for i in np.linspace(0, num_items - 1, num=max_count).round()})


def _batches(dataset: Dataset, indices: list[int], batch_size: int) -> Iterator[Z3DSample]:
    for start in range(0, len(indices), batch_size):
        yield collate([dataset[i] for i in indices[start : start + batch_size]])


def training_average(
    dataset: Dataset, *, num_layers: int, max_samples: int | None = None, batch_size: int = 8
) -> AverageLDI:
    """The average-LDI baseline over (evenly spaced) training samples, normalised as the probe's targets."""
    indices = spread_indices(len(dataset), max_samples)
    return average_ldi(
        probe_views(s, num_layers=num_layers)[1] for s in _batches(dataset, indices, batch_size)
    )


@torch.no_grad()
def evaluate_ldi(
    backbone: nn.Module,
    heads: Mapping[str, LDIHead],
    dataset: Dataset,
    *,
    probe: LDIProbeConfig,
    baseline: AverageLDI | None = None,
    batch_size: int = 4,
    max_samples: int | None = None,
) -> dict[str, dict[str, float | None]]:
    """Score each head (and ``avg_mean_map`` / ``avg_mean_scalar`` of ``baseline``) on ``dataset``.

    Returns:
        name -> :meth:`LDIScores.summary` (per-layer and overall AbsRel, δ<1.25, view counts).
    """
    device = next(backbone.parameters()).device
    L = probe.num_layers
    names = list(heads) + ([f"avg_{kind}" for kind in AVERAGE_KINDS] if baseline is not None else [])
    scores = {name: LDIScores(L) for name in names}
    for head in heads.values():
        head.to(device).eval()
    for sample in _batches(dataset, spread_indices(len(dataset), max_samples), batch_size):
        images, gt, _ = probe_views(sample, num_layers=L)
        gt_views = gt.reshape(-1, *gt.shape[2:])  # [B*S, L, H, W]
        taps, grid = encode_taps(backbone, images.to(device))
        preds = {
            name: head(taps, grid=grid).depth.reshape(gt_views.shape).cpu() for name, head in heads.items()
        }
        if baseline is not None:
            if tuple(baseline.mean_map.shape) != tuple(gt_views.shape[1:]):
                raise ValueError(
                    f"baseline.mean_map: shape {tuple(baseline.mean_map.shape)} does not match the "
                    f"evaluation LDI {tuple(gt_views.shape[1:])} (same resolution and layers needed)"
                )
            for kind in AVERAGE_KINDS:
                preds[f"avg_{kind}"] = baseline.predict(kind, num_views=gt_views.shape[0])
        for name, pred in preds.items():
            scores[name].add(
                ldi_view_metrics(pred, gt_views, alignment=probe.alignment, min_valid=probe.min_valid)
            )
    return {name: s.summary() for name, s in scores.items()}


@dataclass(frozen=True)
class LDIProbeReport:
    """What :func:`run_ldi_probe` wrote: the table rows, its Markdown, the probe head directory."""

    rows: list[dict[str, Any]]
    markdown: str
    model_dir: Path


def run_ldi_probe(
    config: LDIProbeTaskConfig,
    *,
    out_dir: str | Path,
    backbone: nn.Module | None = None,
    cpu: bool | None = None,
) -> LDIProbeReport:
    """Train the probe, score it with the baselines, write ``ldi.md`` / ``ldi.json`` to ``out_dir``.

    ``out_dir/train`` holds the loop's outputs (the head in ``train/model``); the average LDI is
    saved as ``average_ldi.safetensors``.
    """
    from safetensors.torch import save_file

    from z3d.train.loop import train
    from z3d.utils.config import config_to_dict
    from z3d.utils.io import atomic_path, write_json_atomic

    out_dir = Path(out_dir)
    backbone = backbone if backbone is not None else load_probe_backbone(config.backbone)
    L, data = config.probe.num_layers, config.data
    eval_set = ldi_dataset(data, data.eval_split)  # fail on a missing split before training
    task = LDIProbeTask(config, backbone=backbone)
    result = train(task, config.train, out_dir=out_dir / "train", cpu=cpu)
    trained = load_ldi_head(result.model_dir)
    initial = LDIHead.from_depth_head(depth_head_of(backbone), num_layers=L)
    baseline = training_average(task.train_dataset(), num_layers=L, max_samples=data.max_baseline_samples)
    scores = evaluate_ldi(
        backbone,
        {"init": initial, "probe": trained},
        eval_set,
        probe=config.probe,
        baseline=baseline,
        batch_size=data.eval_batch_size,
        max_samples=data.max_eval_samples,
    )
    name = type(backbone).__name__
    labels = {
        "avg_mean_map": "Avg LDI (per-pixel mean)",
        "avg_mean_scalar": "Avg LDI (per-layer mean)",
        "init": f"{name} depth in every layer (probe init)",
        "probe": f"{name}-LDI (linear probe)",
    }
    rows = [{"method": label, "key": key, **scores[key]} for key, label in labels.items()]
    table = ldi_table_markdown(rows, num_layers=L)
    header = (
        f"# LDI probe ({name})\n\nbackbone `{config.backbone}`, data `{data.root}`: trained on "
        f"`{data.train_split}` for {config.train.steps} steps, scored on `{data.eval_split}` "
        f"({int(scores['probe']['num_views'])} views); per-layer {config.probe.alignment.mode} alignment.\n\n"
    )
    with atomic_path(out_dir / "ldi.md") as tmp:
        tmp.write_text(header + table)
    write_json_atomic(
        out_dir / "ldi.json",
        {"rows": rows, "config": config_to_dict(config), "train_history": result.history},
    )
    with atomic_path(out_dir / "average_ldi.safetensors") as tmp:
        save_file({"mean_map": baseline.mean_map, "mean_scalar": baseline.mean_scalar}, str(tmp))
    return LDIProbeReport(rows=rows, markdown=table, model_dir=result.model_dir)
