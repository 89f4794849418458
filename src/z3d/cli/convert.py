"""``z3d convert``: an upstream ``.pt`` checkpoint into ``config.json`` + ``model.safetensors``."""

from __future__ import annotations

from pathlib import Path

import typer


def convert(
    checkpoint: Path = typer.Argument(
        ..., help="upstream checkpoint (.pt read with weights_only=True, or .safetensors)"
    ),
    out: Path = typer.Option(..., "--out", help="output directory (written atomically)"),
    arch: str = typer.Option("vggt_1b", "--arch", help="backbone preset the checkpoint belongs to"),
) -> None:
    """Convert a checkpoint to z3d's format (safetensors + config.json)."""
    from z3d.backbones.checkpoint import convert_checkpoint

    path = convert_checkpoint(checkpoint, out, arch=arch)
    typer.echo(f"wrote {path}")
