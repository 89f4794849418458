"""``z3d convert``: an upstream ``.pt`` checkpoint into ``config.json`` + ``model.safetensors``."""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import one_line_errors


@one_line_errors
def convert(
    checkpoint: Path = typer.Argument(
        ..., help="upstream checkpoint (.pt read with weights_only=True, or .safetensors)"
    ),
    out: Path = typer.Option(..., "--out", help="output directory (written atomically)"),
    arch: str = typer.Option("vggt_1b", "--arch", help="backbone preset the checkpoint belongs to"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a non-empty --out"),
) -> None:
    """Convert a checkpoint to z3d's format (safetensors + config.json)."""
    from z3d.backbones.checkpoint import convert_checkpoint
    from z3d.utils.io import check_output_dir

    check_output_dir(out, overwrite=overwrite)
    if not checkpoint.exists():
        raise FileNotFoundError(f"{checkpoint}: checkpoint not found")
    path = convert_checkpoint(checkpoint, out, arch=arch)
    typer.echo(f"wrote {path}")
