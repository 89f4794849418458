"""``z3d figures``: the evaluation suite's figures (and optional demo exports) from saved records.

    z3d figures --eval-dir EVAL_DIR [--out DIR] [--methods Z3D,DD] [--max-rows 4] [--export]

Reads ``EVAL_DIR/predictions/*.npz`` (written by the evaluation runner, format in
:mod:`z3d.eval.records`) in file-name order and writes ``qualitative.png``, ``gradients.png``,
``pointclouds.png`` and, when some record carries ``std__Z3D``, ``uncertainty.png`` into
``--out`` (default ``EVAL_DIR/figures``). ``--export`` adds colour depth PNGs and PLY point
clouds per record under ``OUT/exports`` (:func:`z3d.eval.export.export_record`).
"""

from __future__ import annotations

from pathlib import Path

import typer

from z3d.cli.errors import one_line_errors

_UNCERTAINTY_METHOD = "Z3D"


def _parse_methods(methods: str | None) -> list[str] | None:
    if methods is None:
        return None
    names = [m.strip() for m in methods.split(",") if m.strip()]
    if not names:
        raise typer.BadParameter(f"{methods!r} names no method", param_hint="--methods")
    return names


@one_line_errors
def figures(
    eval_dir: Path = typer.Option(..., "--eval-dir", help="evaluation output holding predictions/*.npz"),
    out: Path | None = typer.Option(None, "--out", help="figure directory (default: EVAL_DIR/figures)"),
    methods: str | None = typer.Option(None, "--methods", help="comma-separated methods (default: all)"),
    max_rows: int = typer.Option(4, "--max-rows", min=1, help="most rows per figure"),
    export: bool = typer.Option(False, "--export/--no-export", help="also write depth PNGs and PLYs"),
    overwrite: bool = typer.Option(False, "--overwrite", help="write into a non-empty --out"),
) -> None:
    """Draw the qualitative, gradient, point-cloud and uncertainty figures of an evaluation."""
    from z3d.eval.export import export_record
    from z3d.eval.figures import gradient_maps, pointcloud_renders, qualitative_grid, uncertainty_map
    from z3d.eval.records import load_record
    from z3d.utils.io import check_output_dir

    check_output_dir(eval_dir / "figures" if out is None else out, overwrite=overwrite)
    pred_dir = eval_dir / "predictions"
    files = sorted(pred_dir.glob("*.npz")) if pred_dir.is_dir() else []
    if not files:
        raise typer.BadParameter(f"no prediction records (*.npz) in {pred_dir}", param_hint="--eval-dir")
    try:
        records = [load_record(f) for f in files]
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--eval-dir") from err
    names = _parse_methods(methods)
    available = {m for r in records for m in r.methods}
    unknown = [m for m in names or [] if m not in available]
    if unknown:
        raise typer.BadParameter(
            f"{unknown} in no record (available: {sorted(available)})", param_hint="--methods"
        )
    out = eval_dir / "figures" if out is None else out

    written = [
        qualitative_grid(records, out / "qualitative.png", methods=names, max_rows=max_rows),
        gradient_maps(records, out / "gradients.png", methods=names, max_rows=max_rows),
        pointcloud_renders(records, out / "pointclouds.png", methods=names, max_rows=max_rows),
    ]
    if any(_UNCERTAINTY_METHOD in r.std for r in records):
        written.append(
            uncertainty_map(records, out / "uncertainty.png", method=_UNCERTAINTY_METHOD, max_rows=max_rows)
        )
    if export:
        for record in records:
            chosen = None if names is None else [m for m in names if m in record.depth]
            written += export_record(record, out / "exports", methods=chosen)
    for path in written:
        typer.echo(str(path))
