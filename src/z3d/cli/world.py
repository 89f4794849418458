"""``z3d world``: generate the toy world of furnished rooms (and preview it)."""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import wrap_commands

app = typer.Typer(
    name="world",
    help="The procedural toy world: furnished rooms rendered by ray casting.",
    no_args_is_help=True,
)


@app.command("generate")
def generate(
    out: Path = typer.Option(..., "--out", help="output root; scenes go to OUT/<split>/<name>/"),
    scenes: int = typer.Option(20, "--scenes", min=0, help="number of scenes"),
    views: int = typer.Option(24, "--views", min=1, help="cameras per scene"),
    res: int = typer.Option(112, "--res", min=8, help="square image side (overridden by --width/--height)"),
    width: int | None = typer.Option(None, "--width", min=8, help="image width"),
    height: int | None = typer.Option(None, "--height", min=8, help="image height"),
    seed: int = typer.Option(0, "--seed", help="base seed (scene i is a function of seed, split, i)"),
    split: str = typer.Option("train", "--split", help="train | test | ood"),
    workers: int = typer.Option(2, "--workers", min=1, help="worker processes"),
    ldi_layers: int = typer.Option(4, "--ldi-layers", min=1, help="surfaces recorded per pixel"),
    fov: float = typer.Option(65.0, "--fov", help="horizontal field of view in degrees"),
    start_index: int = typer.Option(0, "--start-index", min=0, help="index of the first scene"),
    furniture_dir: Path | None = typer.Option(
        None,
        "--furniture-dir",
        help="folder of Sweet Home 3D .sh3f files (default: $Z3D_FURNITURE_DIR or Debian's)",
    ),
    no_furniture: bool = typer.Option(False, "--no-furniture", help="use procedural primitives only"),
    collections: str | None = typer.Option(
        None, "--collections", help="comma-separated furniture collections (default: the split's)"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace scenes that already exist"),
) -> None:
    """Render furnished rooms to the common scene format, in parallel, with a progress bar."""
    import logging
    from dataclasses import replace

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from z3d.utils.io import check_writable_parent
    from z3d.world.generate import SPLIT_CODES, WorldConfig, generate_dataset, scene_name
    from z3d.world.monastery import monastery_path
    from z3d.world.renderer import RenderConfig
    from z3d.world.trajectories import TrajectoryConfig

    console = Console(stderr=True)
    if split not in SPLIT_CODES:
        raise typer.BadParameter(f"--split: {split!r} is not one of {tuple(SPLIT_CODES)}")
    root: str | None = "auto"
    if no_furniture:
        root = None
    elif furniture_dir is not None:
        if not any(furniture_dir.glob("*.sh3f")):
            raise typer.BadParameter(f"--furniture-dir: no .sh3f files in {furniture_dir}")
        root = str(furniture_dir)
    config = WorldConfig(
        split=split,  # type: ignore[arg-type]  # checked above
        seed=seed,
        num_views=views,
        width=width or res,
        height=height or res,
        furniture_root=root,
        collections=None
        if collections is None
        else tuple(c.strip() for c in collections.split(",") if c.strip()),
        trajectory=replace(TrajectoryConfig(), fov_deg=fov),
        render=replace(RenderConfig(), ldi_layers=ldi_layers),
    )
    # Adding a split or more scenes to a root is fine; clobbering scenes that exist is not.
    check_writable_parent(out)
    existing = [
        name for i in range(start_index, start_index + scenes)
        if (out / split / (name := scene_name(config, i))).exists()
    ]  # fmt: skip
    if existing and not overwrite:
        shown = ", ".join(existing[:3]) + (", ..." if len(existing) > 3 else "")
        raise ValueError(
            f"--out: {out / split} already holds {len(existing)} of these scenes ({shown}); pass --overwrite "
            "to replace them, or --start-index to add new ones"
        )
    if split == "ood" and monastery_path() is None:
        console.print(
            "[yellow]notice:[/] pybullet_data not installed: the ood split has no monastery scenes (pip install pybullet)"
        )
    logging.basicConfig(level=logging.WARNING, format="%(message)s")  # shows the fallback notice
    with Progress(
        TextColumn("[bold]world[/] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
    ) as progress:
        task = progress.add_task(split, total=scenes)
        summaries = generate_dataset(
            config,
            out,
            num_scenes=scenes,
            workers=workers,
            start_index=start_index,
            on_done=lambda s: progress.advance(task),
        )
    wall = sum(s.seconds for s in summaries)
    cpu = sum(s.cpu_seconds for s in summaries)
    console.print(
        f"wrote {len(summaries)} scenes to {out / split} (workers: {wall:.1f} s wall, {cpu:.1f} s CPU); "
        f"attribution in {out / 'ATTRIBUTION.md'}"
    )


@app.command("contact-sheet")
def contact_sheet_cmd(
    root: Path = typer.Option(..., "--root", help="output root of `z3d world generate`"),
    out: Path = typer.Option(Path("contact_sheet.png"), "--out", help="PNG to write"),
    split: str | None = typer.Option(None, "--split", help="only this split"),
    num_scenes: int = typer.Option(4, "--scenes", min=1, help="scenes to show"),
    views_per_scene: int = typer.Option(2, "--views-per-scene", min=1, help="views per scene"),
) -> None:
    """Save a contact sheet of RGB / depth / LDI layers of some generated scenes."""
    from z3d.data.scene import list_scenes, read_scene
    from z3d.world.preview import contact_sheet

    dirs = list_scenes(root, split)[:num_scenes]
    if not dirs:
        raise typer.BadParameter(f"--root: no scenes under {root}")
    path = contact_sheet([read_scene(d) for d in dirs], out, views_per_scene=views_per_scene)
    typer.echo(f"wrote {path}")


wrap_commands(app)  # bad input: one line naming the file and field, exit 2 (z3d.cli.errors)
