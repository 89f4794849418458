"""``z3d bundle``: pack a backbone, trained models and demo scenes into one model bundle."""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import one_line_errors


def pack_scenes(src_root: Path, dst_root: Path, *, split: str = "test") -> list[Path]:
    """Copy the mined scenes of ``src_root/split`` without LDI / instance arrays, plus attribution.

    Only what the demo reads travels: RGB, depth, cameras, overlap and mined sequences.
    """
    from dataclasses import replace

    from z3d.data.scene import list_scenes, read_scene, write_scene
    from z3d.world.attribution import write_attribution_file

    written = []
    for scene_dir in list_scenes(src_root, split):
        scene = read_scene(scene_dir, mmap=False, load_ldi=False)
        if not scene.sequences:
            raise ValueError(f"{scene_dir}: no mined sequences (run `z3d data mine` first)")
        slim = replace(scene, ldi=None, instance=None, mesh_path=None, scene_dir=None)
        written.append(write_scene(slim, dst_root))
    if not written:
        raise ValueError(f"{src_root / split}: no scenes")
    write_attribution_file(dst_root)
    return written


def _z3d_setter(options: dict):
    """``edit_config`` for :func:`z3d.zoo.write_bundle`: the Z3D models' inference options set."""
    from z3d.pipeline import set_z3d_options

    def edit(key: str, payload: dict) -> dict:
        return (
            set_z3d_options(payload, where=f"--z3d-{key.removeprefix('z3d_')}", **options)
            if key.startswith("z3d_")
            else payload
        )

    return edit


@one_line_errors
def bundle(
    out: Path = typer.Option(..., "--out", help="bundle directory to write (non-empty: needs --overwrite)"),
    backbone: Path = typer.Option(..., "--backbone", help="z3d backbone directory"),
    z3d_1to1: Path | None = typer.Option(None, "--z3d-1to1", help="Z3D stage-1 model directory"),
    z3d_2to4: Path | None = typer.Option(None, "--z3d-2to4", help="Z3D stage-2 model directory"),
    dd_1to1: Path | None = typer.Option(None, "--dd-1to1", help="DD stage-1 model directory"),
    dd_2to4: Path | None = typer.Option(None, "--dd-2to4", help="DD stage-2 model directory"),
    lvsm: Path | None = typer.Option(None, "--lvsm", help="LVSM model directory"),
    scenes: Path | None = typer.Option(None, "--scenes", help="mined dataset root whose test scenes to ship"),
    fp16: bool = typer.Option(True, "--fp16/--fp32", help="store floating weights as float16"),
    z3d_fill: str | None = typer.Option(
        None, "--z3d-fill", help="the Z3D models' decoding fill: replicate | zeros | source_mean | rendered"
    ),
    z3d_seen_tolerance: float | None = typer.Option(
        None,
        "--z3d-seen-tolerance",
        help="the Z3D models take the reprojected source depth where they agree with it within this "
        "relative tolerance (Z3DConfig.seen_tolerance)",
    ),
    z3d_point_estimate: str | None = typer.Option(
        None,
        "--z3d-point-estimate",
        help="the Z3D models' reported depth: samples | conditional_mean (Z3DConfig.point_estimate)",
    ),
    z3d_mirror_average: bool | None = typer.Option(
        None,
        "--z3d-mirror-average/--no-z3d-mirror-average",
        help="the Z3D models average their depth with that of the mirrored world (Z3DConfig.mirror_average)",
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a non-empty --out"),
) -> None:
    """Write a model bundle (see z3d.zoo): one backbone, the models, optionally demo scenes."""
    import torch

    from z3d.utils.io import check_output_dir
    from z3d.zoo import write_bundle

    options = {
        "fill": z3d_fill, "seen_tolerance": z3d_seen_tolerance, "point_estimate": z3d_point_estimate,
        "mirror_average": z3d_mirror_average,
    }  # fmt: skip
    options = {k: v for k, v in options.items() if v is not None}
    models = {
        k: v
        for k, v in {
            "z3d_1to1": z3d_1to1, "z3d_2to4": z3d_2to4, "dd_1to1": dd_1to1, "dd_2to4": dd_2to4, "lvsm": lvsm,
        }.items()
        if v is not None
    }  # fmt: skip
    try:
        check_output_dir(out, overwrite=overwrite)
        result = write_bundle(
            out, backbone=backbone, models=models, dtype=torch.float16 if fp16 else None,
            edit_config=_z3d_setter(options) if options else None,
        )  # fmt: skip
        if scenes is not None:
            pack_scenes(scenes, result.root / "scenes")
    except (FileNotFoundError, ValueError) as err:
        raise typer.BadParameter(str(err)) from None
    size = sum(p.stat().st_size for p in result.root.rglob("*") if p.is_file())
    typer.echo(f"wrote {result.root} ({', '.join(result.models)}; {size / 1e6:.1f} MB)")
