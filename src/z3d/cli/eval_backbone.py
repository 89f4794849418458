"""``z3d eval backbone``: depth and camera metrics of a trained backbone on a split.

``app`` is a typer group holding the ``backbone`` command; a broader ``z3d eval`` group can
instead register :func:`backbone` directly (``eval_app.command("backbone")(backbone)``).
"""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import wrap_commands

app = typer.Typer(
    name="eval",
    help="Evaluate trained models on the test splits.",
    no_args_is_help=True,
    add_completion=False,
)


def _parse_views(text: str) -> list[int]:
    try:
        views = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"--views: expected comma-separated integers, got {text!r}") from None
    if not views or min(views) < 1:
        raise typer.BadParameter(f"--views: expected positive view counts, got {text!r}")
    return views


@app.command("backbone")
def backbone(
    checkpoint: Path = typer.Option(
        ..., "--checkpoint", help="a z3d backbone directory (config.json + model.safetensors)"
    ),
    data: Path = typer.Option(..., "--data", help="dataset root with mined scenes"),
    split: str = typer.Option("test", "--split", help="train | test | ood"),
    views: str = typer.Option("1,2,4", "--views", help="comma-separated views per input set"),
    sets_per_scene: int = typer.Option(4, "--sets-per-scene", min=1, help="anchor views per scene"),
    overlap: str = typer.Option(
        "0.1,0.95", "--overlap", help="'LO,HI' co-visibility of the views with the anchor"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the view choice"),
    threads: int | None = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
    json_out: Path | None = typer.Option(None, "--json", help="also write the metrics here"),
) -> None:
    """Per-view depth δ<1.25 / AbsRel after IRLS scale-and-shift, and relative camera errors."""
    import torch
    from rich.console import Console
    from rich.table import Table

    from z3d.backbones.checkpoint import load_backbone
    from z3d.eval.backbone import FOV_ERR, ROT_ERR, TRANS_ERR, BackboneEvalConfig, evaluate_backbone
    from z3d.eval.metrics.names import ABS_REL, DELTA1, DELTA2, METRIC_INFO
    from z3d.utils.io import write_json_atomic

    if threads:
        torch.set_num_threads(threads)
    counts = _parse_views(views)
    try:
        lo, hi = (float(v) for v in overlap.split(","))
    except ValueError:
        raise typer.BadParameter(f"--overlap: expected 'LO,HI', got {overlap!r}") from None
    try:
        model = load_backbone(checkpoint)
        results = {
            s: evaluate_backbone(
                model,
                str(data),
                split,
                config=BackboneEvalConfig(
                    num_views=s, sets_per_scene=sets_per_scene, overlap_range=(lo, hi), seed=seed
                ),
            )
            for s in counts
        }
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"z3d eval backbone: {err}", err=True)
        raise typer.Exit(2) from None
    columns = [
        (ABS_REL, METRIC_INFO[ABS_REL].label),
        (DELTA1, METRIC_INFO[DELTA1].label),
        (DELTA2, METRIC_INFO[DELTA2].label),
        (ROT_ERR, "rot. err (°)"),
        (TRANS_ERR, "transl. dir. err (°)"),
        (FOV_ERR, "FoV err (°)"),
    ]
    table = Table(
        title=f"{checkpoint} on {data}/{split}, overlap [{lo}, {hi}) (depth aligned per view, IRLS)"
    )
    table.add_column("views")
    table.add_column("#views scored")
    for _, label in columns:
        table.add_column(label, justify="right")
    for s, res in results.items():
        cells = [f"{res[key]:.4f}" if key in res else "-" for key, _ in columns]
        table.add_row(str(s), str(res["num_views"]), *cells)
    Console().print(table)
    if json_out is not None:
        write_json_atomic(
            json_out,
            {
                "checkpoint": str(checkpoint),
                "data": str(data),
                "split": split,
                "overlap_range": [lo, hi],
                "sets_per_scene": sets_per_scene,
                "seed": seed,
                "results": results,
            },
        )


wrap_commands(app)  # bad input: one line naming the file and field, exit 2 (z3d.cli.errors)
