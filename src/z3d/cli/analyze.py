"""``z3d analyze``: analyses of a frozen 3DFM (supplement §5's layer-subset analysis)."""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import wrap_commands

app = typer.Typer(
    name="analyze",
    help="Analyses: which DPT taps of a frozen 3DFM carry the depth (supplement §5); diagnostics of a trained Z3D.",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def _group() -> None:
    """Analyses of a frozen 3DFM (``z3d analyze layers``)."""
    # A callback keeps the group a group: with a single command typer would collapse it.


@app.command("layers")
def layers(
    backbone: Path = typer.Option(
        ..., "--backbone", help="z3d backbone directory (config.json + model.safetensors)"
    ),
    data: Path = typer.Option(..., "--data", help="dataset root holding <split>/<scene>/"),
    out: Path = typer.Option(..., "--out", help="output directory (layers.md, layers.json, layers.png)"),
    split: str = typer.Option("test", "--split", help="split whose target views are decoded"),
    num_sources: int = typer.Option(1, "--num-sources", min=1, help="source views per sample"),
    num_targets: int = typer.Option(1, "--num-targets", min=1, help="target views per sample"),
    sequence_key: str | None = typer.Option(None, "--sequence-key", help="mined sequences, e.g. '1to1:high'"),
    resolution: str | None = typer.Option(None, "--resolution", help="'H,W' (default: the stored size)"),
    fill: str = typer.Option("replicate,zeros,source_mean", "--fill", help="comma-separated fill modes"),
    align: str = typer.Option("irls", "--align", help="alignment of the GT comparison (DECISIONS §13)"),
    max_samples: int = typer.Option(64, "--max-samples", min=1, help="evenly spaced samples of the split"),
    batch_size: int = typer.Option(4, "--batch-size", min=1, help="samples per batch"),
    seed: int = typer.Option(0, "--seed", help="seed of the per-item generators"),
    device: str = typer.Option("cpu", "--device", help="torch device"),
    overwrite: bool = typer.Option(False, "--overwrite", help="write into a non-empty --out"),
) -> None:
    """Decode target tokens through every subset of the DPT taps with each fill mode; table + figure."""
    from rich.progress import Progress

    from z3d.backbones.checkpoint import load_backbone
    from z3d.cli.probe import parse_resolution
    from z3d.data.dataset import SceneDataset
    from z3d.data.sample import collate
    from z3d.eval.metrics import ALIGN_MODES, AlignmentConfig
    from z3d.probes.layers import LayerAnalysisConfig, analyze_layers, layer_figure, layer_table_markdown
    from z3d.probes.ldi_task import spread_indices
    from z3d.utils.io import atomic_path, check_output_dir, write_json_atomic

    check_output_dir(out, overwrite=overwrite)
    if align not in ALIGN_MODES:
        raise typer.BadParameter(f"--align: {align!r} is not one of {ALIGN_MODES}")
    try:
        config = LayerAnalysisConfig(
            fill_modes=tuple(m.strip() for m in fill.split(",") if m.strip()),  # type: ignore[arg-type]
            alignment=AlignmentConfig(mode=align),  # type: ignore[arg-type]
        )
        model = load_backbone(backbone, device=device)
        dataset = SceneDataset(
            data,
            split,
            num_sources=num_sources,
            num_targets=num_targets,
            sequence_key=sequence_key,
            resolution=parse_resolution(resolution),
            seed=seed,
            load_ldi=False,
        )
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(1) from None
    indices = spread_indices(len(dataset), max_samples)
    chunks = [indices[i : i + batch_size] for i in range(0, len(indices), batch_size)]
    with Progress(transient=True) as progress:
        bar = progress.add_task("decoding tap subsets", total=len(chunks))

        def batches():
            for chunk in chunks:
                yield collate([dataset[i] for i in chunk])
                progress.advance(bar)

        rows = analyze_layers(model, batches(), config=config)
    name = type(model).__name__
    table = layer_table_markdown(rows)
    header = (
        f"# Layer-subset analysis ({name})\n\nbackbone `{backbone}`, data `{data}` split `{split}`: "
        f"{rows[0]['num_views']} target views ({num_sources}to{num_targets}); "
        f"'vs full' is unaligned, 'vs GT' uses {align} alignment.\n\n"
    )
    with atomic_path(out / "layers.md") as tmp:
        tmp.write_text(header + table)
    write_json_atomic(
        out / "layers.json", {"backbone": str(backbone), "tap_layers": list(model.tap_layers), "rows": rows}
    )
    layer_figure(rows, out / "layers.png", title=f"{name}: depth from subsets of the DPT taps")
    typer.echo(table, nl=False)
    typer.echo(f"wrote {out / 'layers.md'}, {out / 'layers.json'} and {out / 'layers.png'}", err=True)


@app.command("z3d")
def z3d_diagnostics(
    checkpoint: str = typer.Option(
        "toy", "--checkpoint", help="Z3D pipeline directory, bundle member or 'toy'"
    ),
    data: Path = typer.Option(..., "--data", help="dataset root holding <split>/<scene>/ (mined)"),
    out: Path = typer.Option(..., "--out", help="output directory (z3d_diagnostics.md, .json)"),
    protocol: str = typer.Option("1to1", "--protocol", help="1to1 or 2to4"),
    split: str = typer.Option("test", "--split", help="held-out split"),
    train_split: str = typer.Option("train", "--train-split", help="the training rooms' split (fit)"),
    samples: int = typer.Option(20, "--samples", min=1, help="samples per measurement"),
    num_steps: int = typer.Option(50, "--num-steps", min=1, help="Euler steps (all but the steps sweep)"),
    steps: str = typer.Option("1,2,4,10,50", "--steps", help="comma-separated step counts of the sweep"),
    seed: int = typer.Option(0, "--seed", help="noise seed"),
    uncertainty_samples: int = typer.Option(
        4, "--uncertainty-samples", min=2, help="samples per target whose std is the uncertainty"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing report in --out"),
) -> None:
    """Diagnose a Z3D model: identity probe, train vs held-out, σ bands, steps, std vs error."""
    import json

    import torch

    from z3d.eval.diagnostics import DiagnosticsConfig, diagnostics_markdown, run_diagnostics
    from z3d.pipeline import Z3DPipeline
    from z3d.utils.io import atomic_path, write_json_atomic

    report_md, report_json = out / "z3d_diagnostics.md", out / "z3d_diagnostics.json"
    if not overwrite and (report_md.exists() or report_json.exists()):
        typer.echo(f"error: {report_json}: a report exists; pass --overwrite to replace it", err=True)
        raise typer.Exit(2)
    try:
        step_counts = tuple(int(s) for s in steps.split(",") if s.strip())
        config = DiagnosticsConfig(
            protocol=protocol, split=split, train_split=train_split, samples=samples,
            steps=step_counts, num_steps=num_steps, seed=seed, uncertainty_samples=uncertainty_samples,
        )  # fmt: skip
        pipeline = Z3DPipeline.from_pretrained(checkpoint, mixed_precision="auto")
        with torch.no_grad():
            report = run_diagnostics(pipeline, data, config)
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    report["config"]["checkpoint"] = checkpoint
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(report_json, json.loads(json.dumps(report)))
    table = diagnostics_markdown(report)
    with atomic_path(report_md) as tmp:
        tmp.write_text(table)
    typer.echo(table, nl=False)


wrap_commands(app)  # bad input: one line naming the file and field, exit 2 (z3d.cli.errors)
