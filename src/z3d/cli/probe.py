"""``z3d probe``: probes of what a frozen 3DFM's tokens know (paper §3.1)."""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import wrap_commands

app = typer.Typer(
    name="probe",
    help="Probes of a frozen 3DFM: the linear layered-depth (LDI) probe of paper §3.1.",
    no_args_is_help=True,
    add_completion=False,
)


def parse_resolution(text: str | None) -> tuple[int, int] | None:
    """``"112,112"`` -> ``(112, 112)``; None passes through."""
    if text is None:
        return None
    try:
        height, width = (int(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"--resolution: expected 'H,W', got {text!r}") from None
    return height, width


@app.callback()
def _group() -> None:
    """Probes of a frozen 3DFM (``z3d probe ldi``)."""
    # A callback keeps the group a group: with a single command typer would collapse it.


@app.command("ldi")
def ldi(
    backbone: Path = typer.Option(
        ..., "--backbone", help="z3d backbone directory (config.json + model.safetensors)"
    ),
    data: Path = typer.Option(..., "--data", help="dataset root with <split>/<scene>/ldi.npy"),
    out: Path = typer.Option(..., "--out", help="output directory (ldi.md, ldi.json, train/model)"),
    steps: int = typer.Option(300, "--steps", min=1, help="optimiser steps of the probe's last layer"),
    batch_size: int = typer.Option(4, "--batch-size", min=1, help="samples per step"),
    lr: float = typer.Option(1e-3, "--lr", help="AdamW learning rate"),
    train_split: str = typer.Option("train", "--train-split", help="split the probe is trained on"),
    eval_split: str = typer.Option("test", "--eval-split", help="split the table is computed on"),
    num_sources: int = typer.Option(1, "--num-sources", min=1, help="source views per sample"),
    num_targets: int = typer.Option(
        1, "--num-targets", min=1, help="target views per sample (all views are probed)"
    ),
    sequence_key: str | None = typer.Option(None, "--sequence-key", help="mined sequences, e.g. '1to1:high'"),
    resolution: str | None = typer.Option(None, "--resolution", help="'H,W' (default: the stored size)"),
    loss: str = typer.Option("conf_l1_log", "--loss", help="conf_l1_log | l1_log"),
    max_eval_samples: int = typer.Option(400, "--max-eval-samples", min=1, help="evenly spaced eval samples"),
    max_baseline_samples: int = typer.Option(
        2000, "--max-baseline-samples", min=1, help="evenly spaced training samples of the average LDI"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the data order"),
    cpu: bool = typer.Option(False, "--cpu", help="train on the CPU even when a GPU is present"),
    overwrite: bool = typer.Option(False, "--overwrite", help="start over in a non-empty --out"),
) -> None:
    """Train the linear LDI probe on a frozen backbone and write the paper's LDI table."""
    from dataclasses import replace
    from typing import get_args

    from z3d.probes.ldi import LDIProbeConfig, ProbeLoss
    from z3d.probes.ldi_task import LDIDataConfig, LDIProbeTaskConfig, run_ldi_probe
    from z3d.train.loop import claim_run_dir
    from z3d.utils.io import check_output_dir

    check_output_dir(out, overwrite=overwrite)
    claim_run_dir(out / "train", resume=False, overwrite=overwrite)  # the probe's own training run
    if loss not in get_args(ProbeLoss):
        raise typer.BadParameter(f"--loss: {loss!r} is not one of {get_args(ProbeLoss)}")
    base = LDIProbeTaskConfig().train
    config = LDIProbeTaskConfig(
        probe=LDIProbeConfig(loss=loss),  # type: ignore[arg-type]
        data=LDIDataConfig(
            root=str(data),
            train_split=train_split,
            eval_split=eval_split,
            num_sources=num_sources,
            num_targets=num_targets,
            sequence_key=sequence_key,
            resolution=parse_resolution(resolution),
            max_eval_samples=max_eval_samples,
            max_baseline_samples=max_baseline_samples,
            seed=seed,
        ),
        train=replace(base, steps=steps, batch_size=batch_size, optim=replace(base.optim, lr=lr), seed=seed),
        backbone=str(backbone),
    )
    try:
        report = run_ldi_probe(config, out_dir=out, cpu=True if cpu else None)
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(1) from None
    typer.echo(report.markdown, nl=False)
    typer.echo(f"wrote {out / 'ldi.md'}, {out / 'ldi.json'} and the probe head {report.model_dir}", err=True)


wrap_commands(app)  # bad input: one line naming the file and field, exit 2 (z3d.cli.errors)
