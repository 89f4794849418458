"""``z3d eval``: every method on a dataset's mined sequences -> JSONL, means, paper tables.

``z3d eval --checkpoint DIR --data DIR --protocol 1to1|2to4 [--gt true|3dfm] --out DIR``
runs the runner (:mod:`z3d.eval.runner`); ``z3d eval backbone`` scores a 3DFM alone.
"""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli import eval_backbone
from z3d.cli.errors import wrap_commands

app = typer.Typer(
    name="eval",
    help=(
        "Evaluate Z3D and the baselines on mined sequences (z3d eval --checkpoint ... --data ... "
        "--protocol ... --out ...), or a backbone (z3d eval backbone)."
    ),
    invoke_without_command=True,
    add_completion=False,
)
app.command("backbone")(eval_backbone.backbone)


def _split_list(text: str, option: str) -> tuple[str, ...]:
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    if not items:
        raise typer.BadParameter(f"{option}: expected a comma-separated list, got {text!r}")
    return items


def _available_methods(sources, requested: str | None) -> tuple[str, ...]:
    from z3d.eval.methods import DD, LVSM, METHOD_NAMES, Z3D

    if requested is not None:
        return _split_list(requested, "--methods")
    have = {Z3D: sources.z3d, DD: sources.dd, LVSM: sources.lvsm}
    return tuple(m for m in METHOD_NAMES if have.get(m, True) is not None)


@app.callback()
def run(
    ctx: typer.Context,
    checkpoint: str | None = typer.Option(
        None, "--checkpoint", help="a model bundle, 'toy' (the bundled models) or a Z3D pipeline directory"
    ),
    data: Path | None = typer.Option(None, "--data", help="dataset root with mined scenes"),
    protocol: str = typer.Option("1to1", "--protocol", help="1to1 | 2to4"),
    gt: str = typer.Option("true", "--gt", help="true (dataset depth) | 3dfm (pseudo-GT)"),
    out: Path | None = typer.Option(None, "--out", help="output directory (reruns resume)"),
    split: str = typer.Option("test", "--split", help="test | ood | ..."),
    buckets: str = typer.Option("high,low", "--buckets", help="overlap buckets of the mined sequences"),
    methods: str | None = typer.Option(
        None,
        "--methods",
        help="comma list of Z3D, DD, LVSM+3DFM, Reprojection, '3DFM oracle' (default: all available), "
        "and Render+3DFM (only when named)",
    ),
    dd: Path | None = typer.Option(None, "--dd", help="a DD model directory (overrides the bundle's)"),
    lvsm: Path | None = typer.Option(None, "--lvsm", help="an LVSM model directory (overrides the bundle's)"),
    num_steps: int = typer.Option(50, "--num-steps", min=1, help="solver steps of Z3D and DD"),
    solver: str = typer.Option(
        "euler",
        "--solver",
        help="ODE solver of Z3D and DD: euler | heun | unipc (heun: 2 evaluations per step)",
    ),
    samples: int = typer.Option(1, "--samples", min=1, help="samples averaged per target (Z3D, DD)"),
    point_estimate: str | None = typer.Option(
        None,
        "--point-estimate",
        help="Z3D's depth: samples (their mean) | conditional_mean (the denoiser's estimate at sigma = 1, "
        "samples for the spread); default: the model's Z3DConfig.point_estimate",
    ),
    mirror_average: str | None = typer.Option(
        None,
        "--mirror-average",
        help="comma list of baselines averaged with their prediction of the mirrored sample (e.g. DD; "
        "Z3D's is its model's Z3DConfig.mirror_average)",
    ),
    max_per_scene: int | None = typer.Option(
        None, "--max-per-scene", min=1, help="first N sequences per scene and bucket"
    ),
    max_per_bucket: int | None = typer.Option(
        None, "--max-per-bucket", min=1, help="first N sequences per bucket"
    ),
    seed: int = typer.Option(
        0, "--seed", help="noise seed (each sample's is a function of it and the sample id)"
    ),
    save_predictions: int = typer.Option(
        4, "--save-predictions", min=0, help="records per bucket for figures"
    ),
    pc_protocol: str = typer.Option(
        "aligned", "--pc-protocol", help="aligned | spann3r (median scale + ICP)"
    ),
    units: str = typer.Option("m", "--units", help="m | mm: the dataset's units (spann3r's ICP threshold)"),
    irls_floor: float = typer.Option(
        1e-6,
        "--irls-floor",
        help="the IRLS alignment's residual floor, times the GT's median depth (DECISIONS 13: 1e-6; 1e-3 "
        "keeps a sample's AbsRel stable under float rounding of the depth, docs/evaluation.md)",
    ),
    threads: int | None = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="start over in an --out that holds another run (else a rerun resumes it)"
    ),
) -> None:
    """Run the evaluation when no subcommand is given."""
    if ctx.invoked_subcommand is not None:
        return
    missing = [n for n, v in (("--checkpoint", checkpoint), ("--data", data), ("--out", out)) if v is None]
    if missing:
        raise typer.BadParameter(f"missing {', '.join(missing)} (see z3d eval --help)")
    from dataclasses import replace

    import torch
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    from z3d.eval.loading import build_methods, checkpoint_identity, method_sources
    from z3d.eval.metrics.alignment import AlignmentConfig
    from z3d.eval.metrics.pointcloud import PointCloudConfig, spann3r_config
    from z3d.eval.runner import DEFAULT_QUERY_POINTS, EvalConfig, claim_run_dir, evaluate, run_identity
    from z3d.eval.tables import format_markdown, summarize

    if threads:
        torch.set_num_threads(threads)
    try:
        if pc_protocol not in ("aligned", "spann3r"):
            raise ValueError(f"--pc-protocol: expected aligned or spann3r, got {pc_protocol!r}")
        pc = spann3r_config(units) if pc_protocol == "spann3r" else PointCloudConfig(protocol=pc_protocol)  # type: ignore[arg-type]
        if not 0 < irls_floor < float("inf"):
            raise ValueError(f"--irls-floor: expected a finite number > 0, got {irls_floor!r}")
        alignment = AlignmentConfig(eps_rel=irls_floor)
        pc = replace(
            pc, max_query_points=DEFAULT_QUERY_POINTS, alignment=replace(pc.alignment, eps_rel=irls_floor)
        )
        config = EvalConfig(
            protocol=protocol, split=split, buckets=_split_list(buckets, "--buckets"), gt=gt,  # type: ignore[arg-type]
            max_per_scene=max_per_scene, max_per_bucket=max_per_bucket, seed=seed, save_predictions=save_predictions,
            pointcloud=pc, alignment=alignment,
        )  # fmt: skip
        sources = method_sources(checkpoint, protocol=protocol, dd=dd, lvsm=lvsm)
        names = _available_methods(sources, methods)
        identity = {
            "checkpoint": checkpoint_identity(sources, names),
            "num_steps": num_steps,
            "samples": samples,
            "solver": solver,
        }
        if point_estimate is not None:  # runs made before the option keep their identity
            identity["point_estimate"] = point_estimate
        mirrored = _split_list(mirror_average, "--mirror-average") if mirror_average else ()
        if mirrored:  # likewise
            identity["mirror_average"] = list(mirrored)
        # Refuse another run's --out before any model is loaded (evaluate claims it for real).
        claim_run_dir(out, run_identity(config, methods=names, root=data, extra=identity),
                      overwrite=overwrite, check_only=True)  # fmt: skip
        built, backbone = build_methods(
            sources, names=names, num_steps=num_steps, num_samples=samples, solver=solver,
            z3d_point_estimate=point_estimate, mirror_average=mirrored,
        )  # fmt: skip
    except (ValueError, FileNotFoundError, KeyError) as err:
        raise typer.BadParameter(str(err)) from None
    console = Console()
    console.print(f"{len(built)} methods ({', '.join(names)}) on the {protocol} samples of {data}/{split}")
    columns = (BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress("[progress.description]{task.description}", *columns, console=console) as bar:
        task = bar.add_task(f"eval {split} {protocol}", total=None)
        try:
            rows = evaluate(
                built, data, out, config=config, backbone=backbone, identity=identity, overwrite=overwrite,
                progress=lambda done, total: bar.update(task, completed=done, total=total),
            )  # fmt: skip
        except (ValueError, FileNotFoundError) as err:
            raise typer.BadParameter(str(err)) from None
    rows = [r for r in rows if r["split"] == split and r["protocol"] == protocol and r["gt"] == gt]
    title = f"{split}, {protocol}, GT: {gt} ({checkpoint})"
    table = summarize(rows, out, title=title)
    console.print(format_markdown(table, title=title), markup=False, soft_wrap=True)
    console.print(f"wrote {out / 'samples.jsonl'}, {out / 'table.md'}, {out / 'table.tex'}")


@app.command("report")
def report(
    runs: list[Path] = typer.Argument(..., help="output directories of `z3d eval` runs"),
    group: str = typer.Option("all", "--group", help="bucket of each run: all | high | low"),
    metrics: str = typer.Option(
        "acc_mean,comp_mean,abs_rel,delta1",
        "--metrics",
        help="comma list of metric names (z3d.eval.metrics.names)",
    ),
    labels: str | None = typer.Option(None, "--labels", help="comma list: a column-group label per run"),
    title: str | None = typer.Option(None, "--title", help="table title"),
    out: Path | None = typer.Option(None, "--out", help="also write the Markdown here (.tex beside it)"),
) -> None:
    """Combine several runs' means into one table (column groups = runs), Markdown + LaTeX."""
    import json

    from z3d.eval.metrics.names import METRIC_INFO
    from z3d.eval.tables import combine_runs, format_latex, format_markdown
    from z3d.utils.io import atomic_path

    names = _split_list(metrics, "--metrics")
    unknown = [m for m in names if m not in METRIC_INFO]
    if unknown:
        raise typer.BadParameter(f"--metrics: unknown {unknown} (known: {sorted(METRIC_INFO)})")
    names_of_runs = [r.name for r in runs] if labels is None else list(_split_list(labels, "--labels"))
    if len(names_of_runs) != len(runs):
        raise typer.BadParameter(f"--labels: {len(names_of_runs)} labels for {len(runs)} runs")
    loaded = []
    for run, label in zip(runs, names_of_runs):
        path = run / "summary.json"
        if not path.is_file():
            raise typer.BadParameter(f"{path}: missing (run `z3d eval ... --out {run}` first)")
        summary = json.loads(path.read_text())
        loaded.append((label, summary["means"]))
    try:
        table = combine_runs(loaded, group=group)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    text = format_markdown(table, metrics=names, title=title)
    typer.echo(text)
    if out is not None:
        with atomic_path(out) as tmp:
            tmp.write_text(text)
        with atomic_path(out.with_suffix(".tex")) as tmp:
            tmp.write_text(format_latex(table, metrics=names, caption=title))


@app.command("compare")
def compare(
    runs: list[Path] = typer.Argument(..., help="output directories of `z3d eval` runs"),
    a: str = typer.Option("Z3D", "--a", help="method a"),
    b: str = typer.Option("Reprojection", "--b", help="method b"),
    metrics: str = typer.Option("abs_rel,delta1,acc_mean", "--metrics", help="comma list of metric names"),
    group: str = typer.Option("all", "--group", help="bucket: all | high | low"),
    labels: str | None = typer.Option(None, "--labels", help="comma list: a row label per run"),
    num_bootstrap: int = typer.Option(10_000, "--bootstrap", min=1, help="bootstrap resamples"),
    seed: int = typer.Option(0, "--seed", help="bootstrap seed"),
    json_out: Path | None = typer.Option(None, "--json", help="also write the comparisons as JSON here"),
    against: Path | None = typer.Option(
        None,
        "--against",
        help="take method b from this run instead (e.g. Z3D of another model, same samples)",
    ),
) -> None:
    """Paired comparison of two methods per run: mean difference and ratio of means, 95 % bootstrap CIs, win rate."""
    from z3d.eval.compare import format_comparisons, paired_comparison
    from z3d.eval.runner import SAMPLES_NAME, read_results
    from z3d.utils.io import write_json_atomic

    names = _split_list(metrics, "--metrics")
    run_labels = [r.name for r in runs] if labels is None else list(_split_list(labels, "--labels"))
    if len(run_labels) != len(runs):
        raise typer.BadParameter(f"--labels: {len(run_labels)} labels for {len(runs)} runs")
    other: list[dict] = []
    b_name = b
    if against is not None:
        path = against / SAMPLES_NAME
        if not path.is_file():
            raise typer.BadParameter(f"{path}: missing (run `z3d eval ... --out {against}` first)")
        b_name = f"{b} ({against.name})"
        other = [{**row, "method": b_name} for row in read_results(path) if row.get("method") == b]
    results = []
    for run, label in zip(runs, run_labels):
        path = run / SAMPLES_NAME
        if not path.is_file():
            raise typer.BadParameter(f"{path}: missing (run `z3d eval ... --out {run}` first)")
        rows = read_results(path)
        if against is not None:
            rows = [row for row in rows if row.get("method") == a] + other
        for metric in names:
            try:
                result = paired_comparison(
                    rows, a=a, b=b_name, metric=metric, group=group, num_bootstrap=num_bootstrap, seed=seed
                )
            except ValueError as err:
                raise typer.BadParameter(f"{path}: {err}") from None
            results.append((label, result))
    typer.echo(format_comparisons(results))
    if json_out is not None:
        write_json_atomic(json_out, [{"label": label, **c.to_dict()} for label, c in results])


wrap_commands(app)  # bad input: one line naming the file and field, exit 2 (z3d.cli.errors)
