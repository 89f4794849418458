"""``z3d predict``: depth at target cameras from a few source images and a trained Z3D.

    z3d predict --images a.jpg b.jpg --targets targets.json --checkpoint RUN/model --out OUT

``--targets`` is one of (see ``docs/predict.md``):

* z3d JSON: a list of targets, or ``{"targets": [...], "sources": [...], "metric_scale": s}``;
  a target is ``{"name", "cam_from_world" (4x4, OpenCV world->camera), "K" (3x3 pixels,
  integer pixel centres), "width", "height"}``; a source is ``{"cam_from_world", "image"?}``
  (aligned with ``--images``, or matched by the image's file name);
* nerfstudio ``transforms.json`` (OpenGL camera-to-world, converted; frames whose file name is
  one of the source images give the source poses, the others are the targets);
* a COLMAP text model (a directory, ``cameras.txt`` or ``images.txt``; same source rule).

Every input is checked before any model work; a failure names the file and the field and
leaves no output directory. Outputs are written to a temporary directory renamed onto
``--out`` only when complete.

``--checkpoint`` is resolved as :meth:`z3d.pipeline.Z3DPipeline.from_pretrained` and
``z3d eval`` resolve it: a saved pipeline, a run directory holding ``model/``, a model bundle
(its stage-2 Z3D, else stage 1), a bundle member (``.../toy/z3d_2to4``) or a shipped name
(``toy``, the default). Targets are denoised in consecutive chunks of the model's trained
group size (a progress bar counts them); see :class:`~z3d.pipeline.Z3DPipeline`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from z3d.cli.errors import one_line_errors

if TYPE_CHECKING:
    from z3d.cli.targets import TargetSet

# The parsers and writers live in z3d.cli.targets (numpy, torch): imported on first use, so
# that `z3d --help` stays fast; `from z3d.cli.predict import read_targets` keeps working.
_FORWARDED = ("TargetSet", "colorize", "read_targets", "write_outputs", "write_ply")


def __getattr__(name: str) -> Any:
    if name in _FORWARDED:
        from z3d.cli import targets

        return getattr(targets, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def resolve_checkpoint(checkpoint: str) -> tuple[Path, Path]:
    """``(pipeline directory, backbone directory)`` for ``--checkpoint`` (the module docstring's rule)."""
    from z3d.eval.loading import method_sources
    from z3d.utils.io import resolve_model_dir
    from z3d.zoo import BUNDLE_NAME, NAMED_BUNDLES, resolve_pipeline

    path = Path(checkpoint)
    if (path / BUNDLE_NAME).is_file() or (not path.exists() and checkpoint in NAMED_BUNDLES):
        sources = method_sources(checkpoint, protocol="2to4")
        if sources.z3d is None:
            raise FileNotFoundError(
                f"{path / BUNDLE_NAME}: field 'models' has no Z3D model (z3d_2to4, z3d_1to1)"
            )
        return sources.z3d, sources.backbone
    return resolve_pipeline(resolve_model_dir(path) if path.exists() else checkpoint)


def _validate(
    images: list[Path], targets: Path, checkpoint: str, out: Path, *, overwrite: bool
) -> tuple[list, TargetSet, tuple[Path, Path]]:
    """Every check that needs no model: images, targets, checkpoint files, target grids, --out."""
    from z3d.cli.targets import read_targets
    from z3d.pipeline import backbone_patch_size, preprocessed_size, read_pipeline_config, read_source_images
    from z3d.utils.io import check_output_dir

    check_output_dir(out, overwrite=overwrite)
    pils = read_source_images(images, field="--images")
    target_set = read_targets(targets, image_names=[p.name for p in images])
    model_dir, backbone_dir = resolve_checkpoint(checkpoint)
    config, pre, _meta = read_pipeline_config(model_dir, backbone_dir=backbone_dir)
    if len(pils) > config.dit.max_views:
        raise ValueError(
            f"--images: {len(pils)} source images; the model {model_dir} takes at most "
            f"{config.dit.max_views} (its config.json field 'z3d.dit.max_views')"
        )
    patch = backbone_patch_size(backbone_dir)
    size = dict(mode=pre.mode, target_size=pre.target_size, patch_size=patch)
    grid = preprocessed_size(pils[0].size, **size)
    for name, wh in zip(target_set.names, target_set.sizes):
        if preprocessed_size(wh, **size) != grid:
            raise ValueError(
                f"{targets}: target {name!r} is {wh[0]}x{wh[1]}; its aspect ratio differs from the source "
                f"images' {pils[0].size[0]}x{pils[0].size[1]} (depth is predicted on the sources' grid)"
            )
    return pils, target_set, (model_dir, backbone_dir)


@one_line_errors
def predict(
    images: list[Path] = typer.Option(
        ..., "--images", help="source images, source 0 first: --images a.jpg b.jpg"
    ),
    more_images: list[Path] | None = typer.Argument(None, help="further source images (after --images)"),
    targets: Path = typer.Option(
        ..., "--targets", help="targets.json, nerfstudio transforms.json or COLMAP text"
    ),
    checkpoint: str = typer.Option(
        "toy",
        "--checkpoint",
        help="a Z3D pipeline or run directory, a model bundle, a bundle member or 'toy'",
    ),
    out: Path = typer.Option(..., "--out", help="output directory (written atomically)"),
    num_samples: int = typer.Option(1, "--num-samples", min=1, help="samples; > 1 also writes uncertainty"),
    steps: int = typer.Option(50, "--steps", min=1, help="solver steps"),
    solver: str = typer.Option(
        "euler", "--solver", help="ODE solver: euler | heun | unipc (heun: 2 evaluations per step)"
    ),
    seed: int = typer.Option(0, "--seed", help="noise seed (target i's noise depends on it and i only)"),
    point_estimate: str | None = typer.Option(
        None,
        "--point-estimate",
        help="the depth written: samples (their mean) | conditional_mean (the denoiser's estimate at "
        "sigma = 1; the samples give the uncertainty); default: the model's",
    ),
    metric_scale: float | None = typer.Option(
        None, "--metric-scale", help="source 0's median depth in your units"
    ),
    png_scale: float = typer.Option(1000.0, "--png-scale", help="16-bit PNG = round(depth * this)"),
    device: str | None = typer.Option(None, "--device", help="torch device (default: cuda if present)"),
    precision: str = typer.Option("auto", "--precision", help="auto | no | bf16"),
    fov_tolerance: float = typer.Option(
        0.05,
        "--fov-tolerance",
        help="pose12 models: largest relative FoV difference target vs sources (inf: off)",
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --out"),
) -> None:
    """Synthesise depth at target cameras from source images with a trained Z3D."""
    all_images = [*images, *(more_images or [])]
    if precision not in ("auto", "no", "bf16"):
        raise ValueError(f"--precision: {precision!r} is not one of auto, no, bf16")
    if not (png_scale > 0 and math.isfinite(png_scale)):
        raise ValueError(f"--png-scale: must be a positive number, got {png_scale}")
    if metric_scale is not None and not (metric_scale > 0 and math.isfinite(metric_scale)):
        raise ValueError(f"--metric-scale: must be a positive number, got {metric_scale}")
    if not fov_tolerance >= 0:
        raise ValueError(f"--fov-tolerance: must be >= 0 (inf turns the check off), got {fov_tolerance}")
    pils, target_set, (model_dir, backbone_dir) = _validate(
        all_images, targets, checkpoint, out, overwrite=overwrite
    )

    import torch
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    from z3d.backbones.checkpoint import load_pretrained
    from z3d.cli.targets import print_summary, write_outputs
    from z3d.diffusion.sampling import get_solver
    from z3d.pipeline import Z3DPipeline
    from z3d.utils.io import atomic_dir

    get_solver(solver)  # an unknown name fails before any model loads
    from typing import get_args

    from z3d.model import Z3DPointEstimate

    if point_estimate is not None and point_estimate not in get_args(Z3DPointEstimate):
        raise ValueError(
            f"--point-estimate: {point_estimate!r} is not one of {', '.join(get_args(Z3DPointEstimate))}"
        )
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    backbone = load_pretrained(backbone_dir, device="cpu")
    pipe = Z3DPipeline.from_pretrained(model_dir, device=device, mixed_precision=precision, backbone=backbone)  # type: ignore[arg-type]
    src_pose = target_set.source_cam_from_world
    columns = (BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress("[progress.description]{task.description}", *columns, transient=True) as bar:
        task = bar.add_task(f"targets (chunks of {pipe.target_group_size})", total=len(target_set.names))
        prediction = pipe(
            pils,
            targets_cam_from_world=torch.from_numpy(target_set.cam_from_world),
            targets_K=torch.from_numpy(target_set.K),
            targets_image_size=list(target_set.sizes),
            source_cam_from_world=None if src_pose is None else torch.from_numpy(src_pose),
            metric_scale=metric_scale if metric_scale is not None else target_set.metric_scale,
            num_steps=steps,
            num_samples=num_samples,
            seed=seed,
            solver=solver,
            target_names=target_set.names,
            progress=lambda done, total: bar.update(task, completed=done, total=total),
            fov_tolerance=None if math.isinf(fov_tolerance) else fov_tolerance,
            point_estimate=point_estimate,
        )
    with atomic_dir(out) as tmp:
        rows = write_outputs(tmp, prediction, target_set, png_scale=png_scale)
    print_summary(rows, prediction, out)
    for note in target_set.notes:
        typer.echo(f"note: {note}", err=True)
