"""``z3d train dd`` and ``z3d train lvsm``: train the Depth Diffusion and LVSM baselines.

Registered under the ``train`` group (``z3d.cli.main``)::

    z3d train dd   --data DIR --out DIR --backbone DIR [--preset dd_toy|dd_toy_2to4] [--init DIR]
                   [--steps N] [--resume] [--set key=value ...] [--cpu] [--threads N]
    z3d train lvsm --data DIR --out DIR [--preset lvsm_toy] [--init DIR] [--steps N] [--resume] ...

The run's configuration (:class:`~z3d.train.dd_task.DDTrainConfig` /
:class:`~z3d.train.lvsm_task.LVSMTrainConfig`) is the preset, then the flags, then ``--set``
dotted overrides onto the same fields (``train.batch_size=4``, ``model.dit.depth=6``,
``data.num_targets=4``; values parsed as JSON, else taken as strings; unknown keys are
errors). It is written to ``OUT/run_config.json``; ``--resume`` requires the same config.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from z3d.cli.errors import one_line_errors

RUN_CONFIG_NAME = "run_config.json"
_SET_HELP = "dotted override key=value of the run config, e.g. train.batch_size=4 (repeatable)"

# The options both commands share (an OptionInfo default may serve several commands).
_DATA = typer.Option(..., "--data", help="dataset root holding <split>/<scene>/")
_OUT = typer.Option(..., "--out", help="run directory: checkpoints, logs, history, model/")
_STEPS = typer.Option(None, "--steps", min=1, help="optimiser steps (default: the preset's)")
_RESUME = typer.Option(False, "--resume", help="continue from the latest checkpoint in --out")
_OVERWRITE = typer.Option(
    False, "--overwrite", help="start over in a non-empty --out (its run's files removed)"
)
_OVERRIDES = typer.Option(None, "--set", help=_SET_HELP)
_CPU = typer.Option(False, "--cpu", help="train on the CPU even when a GPU is present")
_THREADS = typer.Option(None, "--threads", min=1, help="torch CPU threads (1 on a busy machine)")
_PRINT_CONFIG = typer.Option(False, "--print-config", help="print the resolved config and exit")


def apply_overrides(config: Any, overrides: list[str]) -> Any:
    """``config`` with ``key.sub=value`` overrides applied (validated by the dataclasses).

    Raises:
        ValueError: a malformed item, an unknown key or a value of the wrong type.
    """
    from z3d.cli.train import apply_overrides as apply_to_tree
    from z3d.utils.config import config_from_dict, config_to_dict

    return config_from_dict(type(config), apply_to_tree(config_to_dict(config), overrides), where="--set")


def build_run_config(
    presets: dict[str, Callable[[], Any]],
    preset: str,
    *,
    data: Path | None,
    steps: int | None = None,
    init: Path | None = None,
    overrides: list[str] | None = None,
    **fields: Any,
) -> Any:
    """Preset, then the flags (``data``, ``steps``, ``init``, other top-level ``fields``), then ``--set``."""
    if preset not in presets:
        raise ValueError(f"--preset: unknown {preset!r}; known: {sorted(presets)}")
    config = presets[preset]()
    if data is not None:
        config = replace(config, data=replace(config.data, root=str(data)))
    if steps is not None:
        config = replace(config, train=replace(config.train, steps=steps))
    if init is not None:
        config = replace(config, init=str(init))
    config = replace(config, **{k: v for k, v in fields.items() if v is not None})
    return apply_overrides(config, list(overrides or []))


def prepare_run(config: Any, *, out: Path, resume: bool, overwrite: bool = False) -> bool:
    """Claim ``out``, check (on ``--resume``) and write ``OUT/run_config.json``; whether a checkpoint exists."""
    from z3d.train.loop import claim_run_dir, list_checkpoints
    from z3d.utils.config import load_config, save_config

    claim_run_dir(out, resume=resume, overwrite=overwrite)
    config_path = out / RUN_CONFIG_NAME
    has_checkpoint = resume and bool(list_checkpoints(out))
    if resume and config_path.is_file() and load_config(type(config), config_path) != config:
        raise ValueError(f"{config_path}: --resume with a different configuration than the run's own")
    if int(os.environ.get("RANK", "0")) == 0:
        save_config(config, config_path)
    return has_checkpoint


def _run(task: Any, config: Any, *, out: Path, resume: bool, cpu: bool, threads: int | None) -> None:
    from z3d.train.loop import train
    from z3d.utils.runtime import RuntimeConfig, setup_runtime

    setup_runtime(RuntimeConfig(seed=config.train.seed, num_threads=threads))
    result = train(task, config.train, out_dir=out, resume=resume, cpu=cpu or None)
    if result.history:
        typer.echo(f"final loss {result.history[-1][1]:.4f} after {result.history[-1][0]} steps")
    typer.echo(f"model: {result.model_dir}")


def _print(config: Any) -> None:
    from z3d.utils.config import config_to_dict

    typer.echo(json.dumps(config_to_dict(config), indent=2))


@one_line_errors
def dd_command(
    data: Path = _DATA,
    out: Path = _OUT,
    backbone: Path | None = typer.Option(None, "--backbone", help="z3d directory of the frozen 3DFM"),
    preset: str = typer.Option("dd_toy", "--preset", help="dd_toy (1->1) or dd_toy_2to4 (2->4, with --init)"),
    init: Path | None = typer.Option(
        None, "--init", help="stage-1 DD model (or run) directory to start from"
    ),
    steps: int | None = _STEPS,
    resume: bool = _RESUME,
    overwrite: bool = _OVERWRITE,
    overrides: list[str] | None = _OVERRIDES,
    cpu: bool = _CPU,
    threads: int | None = _THREADS,
    print_config: bool = _PRINT_CONFIG,
) -> None:
    """Train the Depth Diffusion baseline: Z3D's DiT on the 3DFM's depth patches."""
    from z3d.train.dd_task import DD_PRESETS, DDTask

    try:
        config = build_run_config(
            DD_PRESETS, preset, data=data, steps=steps, init=init, overrides=overrides,
            backbone=str(backbone) if backbone is not None else None,
        )  # fmt: skip
        if print_config:
            return _print(config)
        if not config.backbone:
            raise ValueError("--backbone: the Depth Diffusion baseline needs the 3DFM's directory")
        has_checkpoint = prepare_run(config, out=out, resume=resume, overwrite=overwrite)
        task = DDTask(config, calibrate=not has_checkpoint, device="cpu" if cpu else None)
    except (ValueError, FileNotFoundError) as err:
        raise typer.BadParameter(str(err)) from None
    if preset == "dd_toy_2to4" and not config.init and not resume:
        typer.echo("warning: stage 2 without --init (Z3D's recipe starts 2->4 from stage 1)", err=True)
    _run(task, config, out=out, resume=resume, cpu=cpu, threads=threads)


@one_line_errors
def lvsm_command(
    data: Path = _DATA,
    out: Path = _OUT,
    preset: str = typer.Option("lvsm_toy", "--preset", help="lvsm_toy"),
    init: Path | None = typer.Option(None, "--init", help="LVSM model (or run) directory to start from"),
    steps: int | None = _STEPS,
    resume: bool = _RESUME,
    overwrite: bool = _OVERWRITE,
    overrides: list[str] | None = _OVERRIDES,
    cpu: bool = _CPU,
    threads: int | None = _THREADS,
    print_config: bool = _PRINT_CONFIG,
) -> None:
    """Train the LVSM view synthesiser of the LVSM + 3DFM baseline (RGB only; no 3DFM needed)."""
    from z3d.train.lvsm_task import LVSM_PRESETS, LVSMTask

    try:
        config = build_run_config(
            LVSM_PRESETS, preset, data=data, steps=steps, init=init, overrides=overrides
        )
        if print_config:
            return _print(config)
        prepare_run(config, out=out, resume=resume, overwrite=overwrite)
        task = LVSMTask(config)
    except (ValueError, FileNotFoundError) as err:
        raise typer.BadParameter(str(err)) from None
    _run(task, config, out=out, resume=resume, cpu=cpu, threads=threads)
