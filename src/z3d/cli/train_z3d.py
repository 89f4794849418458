"""``z3d train z3d``, ``z3d train z3d-export``, ``z3d train z3d-error`` and ``z3d features``: Z3D training, a
checkpoint's export and the training's feature cache.

The run's configuration is one :class:`~z3d.train.z3d_task.Z3DTrainConfig`, built in
this order (later wins):

1. ``--config``: a preset name (``toy``, ``vggt1b``; ``--stage`` picks 1 or 2, DiT widths
   taken from the ``--backbone``'s token dim) or a JSON file: either a full config (the
   ``run_config.json`` a run writes) or ``{"preset": "toy", "stage": 2, ...}`` with nested
   fields that override the preset;
2. the path flags ``--data``, ``--backbone``, ``--init``, ``--features``;
3. ``--set key=value`` dotted overrides onto the same fields (values parsed as JSON, else
   taken as strings); unknown keys are errors.

Run it on several GPUs or nodes with ``accelerate launch ... -m z3d.cli.train_z3d ...`` (or
the ``z3d`` entry point); the same command runs on one CPU.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from z3d.cli.errors import one_line_errors
from z3d.utils.io import read_json_object

if TYPE_CHECKING:  # torch comes with the task module: imported inside the commands (fast --help)
    from z3d.train.z3d_task import Z3DTrainConfig


# -- configuration ----------------------------------------------------------------------------
def _backbone_dims(backbone_dir: Path) -> tuple[str, int, int]:
    """``(arch, token_dim, num_taps)`` of a saved backbone, without loading its weights."""
    import torch

    from z3d.backbones.checkpoint import read_backbone_config
    from z3d.backbones.registry import get_spec

    arch, config = read_backbone_config(backbone_dir)
    with torch.device("meta"):
        model = get_spec(arch).model_cls(config)
    return arch, int(model.token_dim), len(model.tap_layers)


def _merge(base: dict[str, Any], update: dict[str, Any], where: str) -> dict[str, Any]:
    """Nested dict update; keys unknown to ``base`` are errors naming the dotted path."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if key not in out:
            raise ValueError(f"{where}.{key}: unknown key; known: {sorted(out)}")
        if isinstance(out[key], dict) and isinstance(value, dict):
            out[key] = _merge(out[key], value, f"{where}.{key}")
        else:
            out[key] = value
    return out


def preset_config(name: str, *, stage: int = 1, backbone_dir: Path | None = None) -> Z3DTrainConfig:
    """A preset, its DiT sized to the backbone in ``backbone_dir`` when given."""
    from z3d.train.z3d_task import Z3D_PRESETS

    if name not in Z3D_PRESETS:
        raise ValueError(f"--config: unknown preset {name!r}; known: {sorted(Z3D_PRESETS)} (or a JSON file)")
    if stage not in Z3D_PRESETS[name]:
        raise ValueError(f"--stage: {stage} is not one of {sorted(Z3D_PRESETS[name])}")
    factory = Z3D_PRESETS[name][stage]
    if backbone_dir is None:
        return factory()
    _, token_dim, num_taps = _backbone_dims(backbone_dir)
    return factory(token_dim=token_dim, num_taps=num_taps)


def load_train_config(
    spec: str, *, stage: int | None = None, backbone_dir: Path | None = None
) -> Z3DTrainConfig:
    """Resolve ``--config`` (preset name or JSON file) into a config (see the module docstring)."""
    from z3d.train.z3d_task import Z3D_PRESETS, Z3DTrainConfig
    from z3d.utils.config import config_from_dict, config_to_dict

    path = Path(spec)
    if spec in Z3D_PRESETS:
        return preset_config(spec, stage=stage or 1, backbone_dir=backbone_dir)
    if not path.is_file():
        raise ValueError(f"--config: {spec!r} is neither a preset {sorted(Z3D_PRESETS)} nor a JSON file")
    data = read_json_object(path)
    if "config" in data and "class" in data:  # a run's own run_config.json
        data = data["config"]
    if "preset" in data:
        data = dict(data)
        name = data.pop("preset")
        file_stage = data.get("stage", 1)
        if stage is not None and stage != file_stage:
            raise ValueError(f"{path}: field 'stage' is {file_stage}, --stage says {stage}")
        base = preset_config(name, stage=file_stage, backbone_dir=backbone_dir)
        data = _merge(config_to_dict(base), data, str(path))
    elif stage is not None and data.get("stage", 1) != stage:
        raise ValueError(f"{path}: field 'stage' is {data.get('stage', 1)}, --stage says {stage}")
    return config_from_dict(Z3DTrainConfig, data, where=str(path))


def apply_overrides(config: Z3DTrainConfig, overrides: list[str]) -> Z3DTrainConfig:
    """Apply ``key.sub=value`` overrides to the config's fields; unknown keys are errors."""
    from z3d.cli.train import apply_overrides as apply_to_tree
    from z3d.train.z3d_task import Z3DTrainConfig
    from z3d.utils.config import config_from_dict, config_to_dict

    return config_from_dict(Z3DTrainConfig, apply_to_tree(config_to_dict(config), overrides), where="--set")


def build_run_config(
    spec: str,
    *,
    stage: int | None = None,
    data: Path | None = None,
    backbone: Path | None = None,
    init: Path | None = None,
    features: Path | None = None,
    overrides: list[str] | None = None,
) -> Z3DTrainConfig:
    """Preset/JSON, then the path flags, then ``--set`` (the module docstring's order)."""
    from dataclasses import replace

    config = load_train_config(spec, stage=stage, backbone_dir=backbone)
    if data is not None:
        config = replace(config, data=replace(config.data, root=str(data)))
    if features is not None:
        config = replace(config, data=replace(config.data, features=str(features)))
    if backbone is not None:
        arch, _, _ = _backbone_dims(backbone)
        config = replace(config, backbone=str(backbone), model=replace(config.model, backbone_arch=arch))
    if init is not None:
        config = replace(config, init=str(init))
    return apply_overrides(config, list(overrides or []))


# -- commands ---------------------------------------------------------------------------------
@one_line_errors
def z3d_command(
    config: str = typer.Option(..., "--config", help="preset (toy, vggt1b) or a JSON config file"),
    out: Path = typer.Option(..., "--out", help="run directory: checkpoints, logs, history, model/"),
    data: Path | None = typer.Option(None, "--data", help="dataset root holding <split>/<scene>/"),
    stage: int | None = typer.Option(None, "--stage", min=1, max=2, help="1 (1->1) or 2 (2->4)"),
    init: Path | None = typer.Option(None, "--init", help="stage-1 model (or run) directory to start from"),
    backbone: Path | None = typer.Option(None, "--backbone", help="z3d directory of the frozen 3DFM"),
    features: Path | None = typer.Option(None, "--features", help="feature cache from `z3d features`"),
    resume: bool = typer.Option(False, "--resume", help="continue from the latest checkpoint in --out"),
    overwrite: bool = typer.Option(False, "--overwrite", help="start over in a non-empty --out"),
    overrides: list[str] | None = typer.Option(None, "--set", help="dotted override key=value (repeatable)"),
    cpu: bool = typer.Option(False, "--cpu", help="train on the CPU even when a GPU is present"),
    threads: int | None = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
    print_config: bool = typer.Option(False, "--print-config", help="print the resolved config and exit"),
) -> None:
    """Train Z3D (stage 1: 1 -> 1; stage 2: 2 -> 4 from stage-1 weights) with accelerate."""
    from z3d.train.loop import claim_run_dir
    from z3d.train.z3d_task import run_z3d_training
    from z3d.utils.config import config_to_dict
    from z3d.utils.runtime import RuntimeConfig, setup_runtime

    try:
        run_config = build_run_config(
            config,
            stage=stage,
            data=data,
            backbone=backbone,
            init=init,
            features=features,
            overrides=overrides,
        )
    except (ValueError, FileNotFoundError) as err:
        raise typer.BadParameter(str(err)) from None
    if print_config:
        typer.echo(json.dumps(config_to_dict(run_config), indent=2))
        return
    try:
        claim_run_dir(out, resume=resume, overwrite=overwrite)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    if run_config.stage == 2 and not run_config.init and not resume:
        typer.echo("warning: stage 2 without --init (the paper found 2->4 from scratch unstable)", err=True)
    setup_runtime(RuntimeConfig(seed=run_config.train.seed, num_threads=threads))
    result = run_z3d_training(run_config, out_dir=out, resume=resume, cpu=cpu or None)
    if result.history:
        typer.echo(f"final loss {result.history[-1][1]:.4f} after {result.history[-1][0]} steps")
    typer.echo(f"model: {result.model_dir}")


def z3d_export_command(
    run: Path = typer.Option(..., "--run", help="a `z3d train z3d` run directory"),
    out: Path = typer.Option(
        ..., "--out", help="pipeline directory to write (config.json + model.safetensors)"
    ),
    step: int | None = typer.Option(None, "--step", min=1, help="checkpoint step (default: the latest)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a non-empty --out"),
) -> None:
    """Export the EMA weights of a Z3D run's checkpoint as a pipeline, as the run would at that step."""
    from z3d.train.loop import checkpoint_dir, export_checkpoint
    from z3d.train.z3d_task import RUN_CONFIG_NAME, Z3DTask, Z3DTrainConfig, resolve_train_config
    from z3d.utils.config import load_config
    from z3d.utils.io import check_output_dir

    try:
        check_output_dir(out, overwrite=overwrite)
        if not (run / RUN_CONFIG_NAME).is_file():
            raise FileNotFoundError(f"{run / RUN_CONFIG_NAME}: no such file (not a `z3d train z3d` run)")
        config = load_config(Z3DTrainConfig, run / RUN_CONFIG_NAME)
        ckpt = checkpoint_dir(run, step)
        task = Z3DTask(config, calibrate=False, device="cpu")  # the checkpoint holds the statistics
        export_checkpoint(task, resolve_train_config(config, num_processes=1), ckpt, out)
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"z3d train z3d-export: {err}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"exported the EMA weights of {ckpt} to {out}")


def _parse_resolution(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        parts = [int(v) for v in text.split(",")]
    except ValueError:
        raise typer.BadParameter(f"--resolution: expected 'H,W' or 'N', got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 1:
        raise typer.BadParameter(f"--resolution: expected 'H,W' or 'N', got {text!r}")
    return parts[0], parts[1]


@one_line_errors
def features_command(
    backbone: Path = typer.Option(..., "--backbone", help="z3d directory of the frozen 3DFM"),
    data: Path = typer.Option(..., "--data", help="dataset root holding <split>/<scene>/"),
    out: Path = typer.Option(
        ..., "--out", help="cache directory (resumable; complete once index.json exists)"
    ),
    split: str = typer.Option("train", "--split", help="train | test | ood"),
    setting: str = typer.Option("1to1", "--setting", help="sources 'to' targets, e.g. 1to1 or 2to4"),
    sequence_key: str | None = typer.Option(None, "--sequence-key", help="mined key, e.g. 2to4:high"),
    resolution: str | None = typer.Option(None, "--resolution", help="'H,W' (default: stored size)"),
    shard_size: int = typer.Option(256, "--shard-size", min=1, help="samples per shard"),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="samples encoded together"),
    dtype: str = typer.Option("float32", "--dtype", help="float32 | bfloat16 | float16 (tokens)"),
    device: str | None = typer.Option(None, "--device", help="torch device (default: cuda if present)"),
    bf16: bool = typer.Option(False, "--bf16", help="run the backbone under bf16 autocast"),
    seed: int = typer.Option(0, "--seed", help="seed of the per-item generators"),
    length: int | None = typer.Option(
        None, "--length", min=1, help="cache this many samples, each a random mined sequence (default: all)"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a cache of a different plan"),
    render_tokens: bool = typer.Option(
        False,
        "--render-tokens",
        help="also the tokens of the targets rendered from the sources (rays_render)",
    ),
) -> None:
    """Encode a scene set with the frozen backbone once: source taps + target tokens per sample."""
    import torch
    from rich.progress import Progress

    from z3d.backbones.checkpoint import load_backbone, read_backbone_config
    from z3d.data.dataset import SceneDataset
    from z3d.data.scene import parse_sequence_key
    from z3d.train.features import PLAN_NAME, write_feature_cache
    from z3d.utils.config import config_to_dict
    from z3d.utils.io import check_output_dir

    try:
        if not (out / PLAN_NAME).is_file():  # a cache of another plan is refused by write_feature_cache
            check_output_dir(out, overwrite=overwrite)
        num_sources, num_targets, _ = parse_sequence_key(setting)
        arch, backbone_config = read_backbone_config(backbone)
        dataset = SceneDataset(
            data, split, num_sources=num_sources, num_targets=num_targets, sequence_key=sequence_key,
            resolution=_parse_resolution(resolution), seed=seed, load_ldi=False, length=length,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as err:
        raise typer.BadParameter(str(err)) from None
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    model = load_backbone(backbone, device=device).requires_grad_(False)
    info = {"arch": arch, "config": config_to_dict(backbone_config)}
    with Progress() as progress:
        bar = progress.add_task("features", total=len(dataset))
        try:
            write_feature_cache(
                model, dataset, out, backbone_info=info, shard_size=shard_size, batch_size=batch_size,
                dtype=dtype, device=device, autocast_dtype=torch.bfloat16 if bf16 else None,  # type: ignore[arg-type]
                overwrite=overwrite, on_progress=lambda done, _total: progress.update(bar, completed=done),
                render_tokens=render_tokens,
            )  # fmt: skip
        except ValueError as err:
            raise typer.BadParameter(str(err)) from None
    typer.echo(f"wrote {len(dataset)} samples ({setting}) to {out}")


if __name__ == "__main__":  # `accelerate launch -m z3d.cli.train_z3d ...` (and `python -m ...`)
    typer.run(z3d_command)


def z3d_error_command(
    z3d: str = typer.Option(..., "--z3d", help="a trained Z3D pipeline directory or bundled name (toy)"),
    data: Path = typer.Option(..., "--data", help="dataset root whose training split the head is fitted on"),
    out: Path = typer.Option(..., "--out", help="run directory: cached examples, history, model/"),
    val_data: Path | None = typer.Option(
        None, "--val-data", help="dataset root whose test split scores it (1->1): NLL and Spearman"
    ),
    overrides: list[str] | None = typer.Option(
        None, "--set", help="ErrorTrainConfig field=value (repeatable), e.g. steps=3000"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="start over in a directory of another run"),
    threads: int | None = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
) -> None:
    """Fit Z3D's error head (a learnt per-pixel error scale) on a trained model's frozen outputs.

    The examples are cached in OUT/examples; rerunning the same run reuses them. OUT/model is the
    pipeline with the head (its depth unchanged; `depth_error` added). With `--set refine=true`
    a depth refiner (a learnt pixel-space correction of the depth) is fitted first on the same
    examples, and the head on the refined depth; OUT/model then carries both.
    """
    from z3d.cli.train import apply_overrides as apply_dotted
    from z3d.probes.error_task import ErrorTrainConfig, load_error_train_config, run_error_training
    from z3d.utils.config import config_to_dict
    from z3d.utils.runtime import RuntimeConfig, setup_runtime

    try:
        tree = apply_dotted(config_to_dict(ErrorTrainConfig()), list(overrides or []))
        config = load_error_train_config(tree, where="--set")
        setup_runtime(RuntimeConfig(seed=config.seed, num_threads=threads))
        model_dir = run_error_training(z3d, data, out, config=config, val_data=val_data, overwrite=overwrite)
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"z3d train z3d-error: {err}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"model: {model_dir}")
