"""``z3d demo``: the bundled toy models on the bundled held-out scenes (see :mod:`z3d.demo`)."""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import one_line_errors


@one_line_errors
def demo(
    out: Path = typer.Option(
        Path("z3d_demo"), "--out", help="output directory (a rerun of the same run resumes)"
    ),
    bundle: str = typer.Option("toy", "--bundle", help="model bundle directory or shipped name"),
    scenes: Path | None = typer.Option(
        None, "--scenes", help="mined dataset root (default: the bundled scenes)"
    ),
    max_per_scene: int = typer.Option(
        1, "--max-per-scene", min=1, help="sequences per scene and overlap bucket"
    ),
    num_steps: int = typer.Option(
        50, "--num-steps", min=1, help="solver steps of DD (and Z3D without --z3d-steps)"
    ),
    z3d_steps: int | None = typer.Option(
        4, "--z3d-steps", min=1, help="Z3D's solver steps (4 Euler steps match 50: docs/sampling.md)"
    ),
    z3d_solver: str | None = typer.Option("euler", "--z3d-solver", help="Z3D's solver (default: euler)"),
    solver: str = typer.Option(
        "euler",
        "--solver",
        help="ODE solver of DD (and Z3D without --z3d-solver): euler | heun | unipc (heun: 2 evaluations/step)",
    ),
    samples: int = typer.Option(4, "--samples", min=1, help="Z3D samples per target (uncertainty map)"),
    protocols: str = typer.Option("1to1,2to4", "--protocols", help="comma list of 1to1, 2to4"),
    threads: int | None = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
    seed: int = typer.Option(0, "--seed", help="noise seed"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="start over in an --out that holds another demo run"
    ),
) -> None:
    """Run Z3D, DD, LVSM+3DFM, reprojection and the 3DFM oracle on held-out rooms; print the table."""
    import time

    import torch
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from z3d.demo import DemoConfig, run_demo
    from z3d.eval.tables import format_markdown

    if threads:
        torch.set_num_threads(threads)
    names = tuple(p.strip() for p in protocols.split(",") if p.strip())
    config = DemoConfig(
        bundle=bundle, scenes=None if scenes is None else str(scenes), protocols=names,
        max_per_scene=max_per_scene, num_steps=num_steps, num_samples=samples, solver=solver,
        z3d_num_steps=z3d_steps, z3d_solver=z3d_solver, seed=seed, overwrite=overwrite,
    )  # fmt: skip
    console = Console()
    start = time.perf_counter()
    tasks: dict[str, int] = {}
    columns = (
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    try:
        with Progress(*columns, console=console) as bar:

            def progress(protocol: str, done: int, total: int) -> None:
                if protocol not in tasks:
                    tasks[protocol] = bar.add_task(f"demo {protocol}", total=total)
                bar.update(tasks[protocol], completed=done)

            result = run_demo(out, config=config, progress=progress)
    except (FileNotFoundError, ValueError, KeyError) as err:
        raise typer.BadParameter(str(err)) from None
    for protocol, table in result.tables.items():
        console.print(
            format_markdown(table, title=f"{protocol} on the demo scenes"), markup=False, soft_wrap=True
        )
    for path in (p for p in result.files if p.suffix == ".png" and p.parent.name == "figures"):
        console.print(f"figure: {path}", markup=False, soft_wrap=True)
    stages = ", ".join(f"{name} {sec:.1f}" for name, sec in result.timings["stages_s"].items())
    console.print(f"seconds per stage: {stages}", markup=False, soft_wrap=True)
    console.print(f"{len(result.files)} files under {out} in {time.perf_counter() - start:.0f} s")
