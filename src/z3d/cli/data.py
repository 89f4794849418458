"""``z3d data``: convert datasets into the common scene format and mine overlapping views."""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import wrap_commands

app = typer.Typer(
    help="Scenes in the common format: convert raw datasets, compute overlap and mine view sequences.",
    no_args_is_help=True,
    add_completion=False,
)


def _parse_settings(text: str) -> tuple[tuple[int, int], ...]:
    """``"1to1,2to4"`` -> ``((1, 1), (2, 4))``."""
    from z3d.data.scene import parse_sequence_key

    settings = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        k, m, bucket = parse_sequence_key(part)
        if bucket is not None:
            raise typer.BadParameter(
                f"{part!r}: give settings without a bucket (buckets come from --high/--low)"
            )
        settings.append((k, m))
    if not settings:
        raise typer.BadParameter("no settings given")
    return tuple(settings)


def _parse_band(text: str, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"--{name}: expected 'LO,HI', got {text!r}") from None
    return lo, hi


@app.command("mine")
def mine(
    root: Path = typer.Option(..., "--root", help="dataset root holding <split>/<scene>/ directories"),
    split: str | None = typer.Option(None, "--split", help="only this split (train, test or ood)"),
    max_views: int = typer.Option(1000, "--max-views", help="cameras are subsampled evenly to at most this"),
    seed: int = typer.Option(0, "--seed", help="seed of the sequence draws"),
    settings: str = typer.Option("1to1,2to4", "--settings", help="comma-separated k-to-m settings"),
    high: str = typer.Option("0.5,0.95", "--high", help="'LO,HI' co-visibility band of the high bucket"),
    low: str = typer.Option("0.1,0.5", "--low", help="'LO,HI' co-visibility band of the low bucket"),
    rel_tol: float = typer.Option(0.05, "--rel-tol", help="relative depth tolerance of the occlusion test"),
    per_anchor: int = typer.Option(1, "--per-anchor", help="sequences drawn per anchor view and bucket"),
    recompute: bool = typer.Option(False, "--recompute", help="recompute overlap.npy even when up to date"),
    device: str | None = typer.Option(None, "--device", help="torch device for the overlap (default cpu)"),
) -> None:
    """Compute each scene's overlap matrix and mine 1->1, 2->4, ... sequences into scene.json."""
    from rich.progress import Progress

    from z3d.data.mining import MiningConfig, mine_scene
    from z3d.data.overlap import OverlapConfig
    from z3d.data.scene import list_scenes

    try:
        ocfg = OverlapConfig(rel_tol=rel_tol, max_views=max_views)
        mcfg = MiningConfig(
            settings=_parse_settings(settings),
            buckets=(("high", *_parse_band(high, "high")), ("low", *_parse_band(low, "low"))),
            sequences_per_anchor=per_anchor,
            seed=seed,
        )
        scene_dirs = list_scenes(root, split)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    if not scene_dirs:
        typer.echo(f"no scenes under {root}", err=True)
        raise typer.Exit(1)
    from z3d.cli.errors import format_error

    totals: dict[str, int] = {}
    failed: list[str] = []
    with Progress() as progress:
        task = progress.add_task("mining", total=len(scene_dirs))
        for scene_dir in scene_dirs:
            progress.update(task, description=f"mining {scene_dir.parent.name}/{scene_dir.name}")
            try:  # one bad scene is reported; the others are still mined
                counts = mine_scene(
                    scene_dir,
                    overlap_config=ocfg,
                    mining_config=mcfg,
                    recompute_overlap=recompute,
                    device=device,
                )
            except (ValueError, KeyError, OSError) as err:
                failed.append(format_error(err))
                counts = {}
            for key, count in counts.items():
                totals[key] = totals.get(key, 0) + count
            progress.advance(task)
    summary = ", ".join(f"{key}: {count}" for key, count in sorted(totals.items()))
    typer.echo(f"mined {len(scene_dirs) - len(failed)} scenes ({summary})")
    if failed:
        for line in failed:
            typer.echo(f"error: {line}", err=True)
        typer.echo(
            f"error: {len(failed)} of {len(scene_dirs)} scenes failed; the others were mined", err=True
        )
        raise typer.Exit(2)


@app.command("convert")
def convert(
    name: str = typer.Argument(..., help="dataset name (an unknown name lists the known ones)"),
    src: Path = typer.Option(..., "--src", help="the dataset's raw download, in its native layout"),
    out: Path = typer.Option(..., "--out", help="output root of the common format"),
    split: str | None = typer.Option(None, "--split", help="train, test or ood (default: the adapter's)"),
    max_scenes: int | None = typer.Option(None, "--max-scenes", help="convert at most this many scenes"),
    max_views: int | None = typer.Option(None, "--max-views", help="keep at most this many views per scene"),
    resolution: str | None = typer.Option(None, "--resolution", help="output size 'H,W' (default: native)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace scenes that already exist"),
) -> None:
    """Convert a raw dataset into the common scene format (then run ``z3d data mine``)."""
    try:
        from z3d.data import adapters
    except ModuleNotFoundError as err:
        if err.name not in ("z3d.data.adapters", "z3d.data"):
            raise
        typer.echo("z3d data convert: the dataset adapters (z3d.data.adapters) are not installed", err=True)
        raise typer.Exit(1) from None
    kwargs: dict = {"split": split, "max_scenes": max_scenes, "max_views": max_views}
    if resolution is not None:
        try:
            kwargs["resolution"] = tuple(int(v) for v in resolution.split(","))
        except ValueError:
            raise typer.BadParameter(f"--resolution: expected 'H,W', got {resolution!r}") from None
    kwargs = {key: value for key, value in kwargs.items() if value is not None}
    kwargs["overwrite"] = overwrite
    try:
        written = adapters.convert_dataset(name, src, out, **kwargs)
    except ImportError as err:  # an optional reader (h5py, OpenEXR) is missing
        typer.echo(f"z3d data convert: {err} (install the extra: pip install 'z3d[data]')", err=True)
        raise typer.Exit(2) from None
    except (ValueError, FileNotFoundError) as err:
        known = ", ".join(sorted(getattr(adapters, "ADAPTERS", {})))
        typer.echo(f"z3d data convert: {err}" + (f" (datasets: {known})" if known else ""), err=True)
        raise typer.Exit(2) from None
    count = len(written) if isinstance(written, list) else "the"
    typer.echo(f"converted {count} {name} scenes into {out}; next: z3d data mine --root {out}")


wrap_commands(app)  # bad input: one line naming the file and field, exit 2 (z3d.cli.errors)
