"""What the training tasks on a frozen 3DFM share: the backbone, the calibration device, scene data.

:class:`FrozenBackboneTask` is the base of :class:`~z3d.train.z3d_task.Z3DTask` and
:class:`~z3d.train.dd_task.DDTask`: the 3DFM is given (tests) or loaded lazily from its
directory, frozen; calibration runs on a device resolved late (after accelerate has picked
this process's GPU). :func:`scene_dataset` / :func:`val_scene_dataset` build the
:class:`~z3d.data.dataset.SceneDataset` of any data config with the usual fields (Z3D's,
the baselines').
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn
from torch.utils.data import Dataset

log = logging.getLogger(__name__)

__all__ = [
    "FrozenBackboneTask",
    "Outside",
    "SceneDataFields",
    "TrainDataFields",
    "scene_dataset",
    "val_scene_dataset",
]


class SceneDataFields(Protocol):
    """The fields of a data config that choose scene samples (Z3D's, the baselines', the LDI probe's)."""

    root: str | None
    num_sources: int
    num_targets: int
    sequence_key: str | None
    overlap_range: tuple[float, float] | None
    resolution: tuple[int, int] | None
    length: int | None
    seed: int


class TrainDataFields(SceneDataFields, Protocol):
    """A training data config: scene fields plus the validation split (``Z3DDataConfig``, ``BaselineDataConfig``)."""

    split: str
    val_split: str | None


def scene_dataset(config: SceneDataFields, split: str, *, load_ldi: bool = False) -> Dataset:
    """A :class:`~z3d.data.dataset.SceneDataset` of ``split`` (LDI only when asked: the probe's)."""
    from z3d.data.dataset import SceneDataset

    if not config.root:
        raise ValueError("data.root: no dataset directory given (pass --data DIR)")
    return SceneDataset(
        config.root,
        split,
        num_sources=config.num_sources,
        num_targets=config.num_targets,
        sequence_key=config.sequence_key,
        overlap_range=config.overlap_range,
        resolution=config.resolution,
        seed=config.seed,
        length=config.length,
        load_ldi=load_ldi,
    )


def val_scene_dataset(config: TrainDataFields) -> Dataset | None:
    """The validation dataset, or None when ``val_split`` is unset, absent or unusable."""
    if config.val_split is None or not config.root or not (Path(config.root) / config.val_split).is_dir():
        return None
    try:
        return scene_dataset(config, config.val_split)
    except ValueError as err:  # e.g. unmined or empty validation scenes
        log.warning("no validation loss: %s", err)
        return None


class Outside:
    """Holds a module outside its owner's module tree: not in ``state_dict``, not deep-copied.

    A trained module reaches the frozen 3DFM through one of these, so the 3DFM never enters
    checkpoints, EMA copies or DDP's parameter sync, and the loop's deep copy for export does
    not duplicate a 1 B-parameter backbone.
    """

    def __init__(self, module: nn.Module) -> None:
        self.module = module

    def __deepcopy__(self, memo: dict) -> Outside:
        return self


class FrozenBackboneTask:
    """The run config, frozen 3DFM and calibration device of a training task.

    Args:
        config: the run's configuration; its ``backbone`` field is the 3DFM's z3d directory.
        backbone: an already built 3DFM (tests); default: loaded from ``config.backbone``.
        calibrate: calibrate the standardiser in ``build_model`` (skip when resuming: the
            checkpoint restores the statistics).
        device: where calibration runs (default: the current CUDA device, else CPU).

    Raises:
        ValueError: no 3DFM, or :meth:`check_config` rejects the config.
    """

    def __init__(
        self,
        config: Any,
        *,
        backbone: nn.Module | None = None,
        calibrate: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        self.check_config(config)
        if backbone is None and not config.backbone:
            raise ValueError("backbone: no 3DFM directory given (pass --backbone DIR)")
        self.config = config
        self._backbone = backbone
        self._calibrate_enabled = calibrate
        self._device = None if device is None else torch.device(device)
        self._train_set: Dataset | None = None

    @staticmethod
    def check_config(config: Any) -> None:
        """Reject a config the task cannot train from (a subclass's data requirements)."""

    @property
    def device(self) -> torch.device:
        """Where calibration runs; resolved late, after accelerate has picked this process's GPU."""
        if self._device is not None:
            return self._device
        return torch.device(f"cuda:{torch.cuda.current_device()}" if torch.cuda.is_available() else "cpu")

    def load_backbone(self) -> nn.Module:
        if self._backbone is None:
            from z3d.backbones.checkpoint import load_backbone

            self._backbone = load_backbone(self.config.backbone).eval().requires_grad_(False)
        return self._backbone
