"""``z3d train``: train a model family with the one training loop (``z3d.train.loop``).

Each family is one command (``backbone`` here; ``z3d``, ``dd`` and ``lvsm`` join later) built
from the same pieces: a preset gives ``(TrainConfig, <task config>)``, :func:`resolve_run_config`
applies the command's options and ``--set section.field=value`` overrides (unknown keys are
errors), the resolved config is saved to ``OUT/run_config.json`` (a resume must match it), and
:func:`run_task` calls the loop, whose rich progress bar shows the run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from z3d.cli.errors import wrap_commands

app = typer.Typer(
    name="train",
    help="Train z3d models (3D backbone, Z3D, baselines) with one accelerate loop.",
    no_args_is_help=True,
    add_completion=False,
)

RUN_CONFIG_NAME = "run_config.json"


def _parse_value(text: str) -> Any:
    """``--set`` values are JSON (numbers, true/false/null, lists); anything else is a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(tree: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply dotted ``key=value`` overrides to a nested config dict (a copy).

    Raises:
        ValueError: on a malformed override or a key that is not in ``tree``, naming it.
    """
    tree = json.loads(json.dumps(tree))
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected section.field=value")
        parts = key.strip().split(".")
        node = tree
        for depth, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                known = sorted(node) if isinstance(node, dict) else []
                raise ValueError(f"--set {key}: unknown key {'.'.join(parts[: depth + 1])!r}; known: {known}")
            if depth == len(parts) - 1:
                node[part] = _parse_value(raw.strip())
            else:
                node = node[part]
    return tree


def resolve_run_config(
    preset: tuple[Any, Any], *, options: dict[str, Any], overrides: list[str]
) -> tuple[Any, Any, dict[str, Any]]:
    """Preset ``(train, task)`` configs + options (``"section.field": value``) + ``--set``.

    Returns:
        ``(train_config, task_config, tree)`` where ``tree`` is the resolved JSON dict.
    """
    from z3d.utils.config import config_from_dict, config_to_dict

    train_cfg, task_cfg = preset
    tree = {"train": config_to_dict(train_cfg), "task": config_to_dict(task_cfg)}
    given = [f"{key}={json.dumps(value)}" for key, value in options.items() if value is not None]
    tree = apply_overrides(tree, given + list(overrides))
    train_cfg = config_from_dict(type(train_cfg), tree["train"], where="train")
    task_cfg = config_from_dict(type(task_cfg), tree["task"], where="task")
    return train_cfg, task_cfg, tree


def _check_resume(out: Path, tree: dict[str, Any], *, resume: bool) -> None:
    """Refuse to resume a run under a different config (or to overwrite a finished one silently)."""
    path = out / RUN_CONFIG_NAME
    if resume and path.is_file():
        saved = json.loads(path.read_text())
        if saved != tree:
            diff = sorted(
                f"{section}.{key}"
                for section in tree
                for key in tree[section]
                if saved.get(section, {}).get(key) != tree[section][key]
            )
            raise ValueError(f"{path}: --resume with a different config (fields {diff})")


def run_task(
    task: Any,
    train_cfg: Any,
    tree: dict[str, Any],
    *,
    out: Path,
    resume: bool,
    threads: int | None,
    overwrite: bool = False,
):
    """Set up the runtime, save the resolved config and run the loop; returns its result."""
    from z3d.train.loop import claim_run_dir, train
    from z3d.utils.io import write_json_atomic
    from z3d.utils.runtime import RuntimeConfig, setup_runtime

    claim_run_dir(out, resume=resume, overwrite=overwrite)
    _check_resume(out, tree, resume=resume)
    setup_runtime(RuntimeConfig(seed=train_cfg.seed, num_threads=threads))
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / RUN_CONFIG_NAME, tree)
    return train(task, train_cfg, out_dir=out, resume=resume)


@app.command("backbone")
def backbone(
    data: Path = typer.Option(..., "--data", help="dataset root with mined <split>/<scene>/ directories"),
    out: Path = typer.Option(..., "--out", help="run directory (checkpoints, logs, model/)"),
    preset: str = typer.Option(
        "toy", "--preset", help="preset name (z3d.train.backbone_task.BACKBONE_PRESETS)"
    ),
    steps: int | None = typer.Option(None, "--steps", min=1, help="optimiser steps (default: the preset's)"),
    batch_size: int | None = typer.Option(None, "--batch-size", min=1, help="per-device batch"),
    resume: bool = typer.Option(False, "--resume", help="continue from the latest checkpoint in --out"),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="torch CPU threads (1 is fastest on a shared, busy machine)"
    ),
    overrides: list[str] = typer.Option(
        [], "--set", help="override a field: train.X=V or task.X=V (dotted; repeatable)"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="start over in a non-empty --out"),
) -> None:
    """Train a VGGT backbone the way VGGT is trained; exports the EMA weights to OUT/model."""
    from z3d.train.backbone_task import BACKBONE_PRESETS, BackboneTask

    if preset not in BACKBONE_PRESETS:
        raise typer.BadParameter(f"--preset: {preset!r} is not one of {sorted(BACKBONE_PRESETS)}")
    if not data.is_dir():
        raise typer.BadParameter(f"--data: {data} is not a directory")
    options = {"task.data_root": str(data), "train.steps": steps, "train.batch_size": batch_size}
    try:
        train_cfg, task_cfg, tree = resolve_run_config(
            BACKBONE_PRESETS[preset](), options=options, overrides=overrides
        )
        result = run_task(
            BackboneTask(task_cfg),
            train_cfg,
            tree,
            out=out,
            resume=resume,
            threads=threads,
            overwrite=overwrite,
        )
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"z3d train backbone: {err}", err=True)
        raise typer.Exit(2) from None
    last = f"{result.history[-1][1]:.4f}" if result.history else "n/a"
    typer.echo(f"trained {train_cfg.steps} steps (last loss {last}); model: {result.model_dir}")


@app.command("backbone-export")
def backbone_export(
    run: Path = typer.Option(..., "--run", help="a `z3d train backbone` run directory"),
    out: Path = typer.Option(..., "--out", help="model directory to write (config.json + model.safetensors)"),
    step: int | None = typer.Option(None, "--step", min=1, help="checkpoint step (default: the latest)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a non-empty --out"),
) -> None:
    """Export the EMA weights of a backbone run's checkpoint, as the run would at that step."""
    from z3d.train.backbone_task import BackboneTask, BackboneTaskConfig
    from z3d.train.loop import TrainConfig, checkpoint_dir, export_checkpoint
    from z3d.utils.config import config_from_dict
    from z3d.utils.io import check_output_dir, read_json_object

    try:
        check_output_dir(out, overwrite=overwrite)
        tree = read_json_object(run / RUN_CONFIG_NAME)
        if not {"train", "task"} <= set(tree):
            raise ValueError(
                f"{run / RUN_CONFIG_NAME}: expected 'train' and 'task' sections, got {sorted(tree)}"
            )
        train_cfg = config_from_dict(TrainConfig, tree["train"], where=f"{run / RUN_CONFIG_NAME}: train")
        task_cfg = config_from_dict(BackboneTaskConfig, tree["task"], where=f"{run / RUN_CONFIG_NAME}: task")
        ckpt = checkpoint_dir(run, step)
        export_checkpoint(BackboneTask(task_cfg), train_cfg, ckpt, out)
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"z3d train backbone-export: {err}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"exported the EMA weights of {ckpt} to {out}")


wrap_commands(app)  # bad input: one line naming the file and field, exit 2 (z3d.cli.errors)
