"""``z3d demo``: the embedded default end to end, on the bundled held-out scenes.

The package ships the ``toy`` model bundle (:mod:`z3d.zoo`: a tiny VGGT trained on the toy
world, Z3D stage 1 and 2, DD stage 1 and 2, LVSM) and a few pre-rendered held-out rooms
furnished only with public-domain (CC0) models (``z3d/assets/toy/scenes``, attribution in
``ATTRIBUTION.md`` beside them). The demo runs the evaluation runner
(:mod:`z3d.eval.runner`) for 1→1 and 2→4 with every method, prints the metric table, and
writes the figures (qualitative grid, depth gradients, point clouds, Z3D's uncertainty from
several samples) and, per kept sample, colour depth PNGs and ``.ply`` point clouds of the
predicted targets beside the ground truth. ``timings.json`` says where the wall-clock time
went (:data:`TIMINGS_NAME`: model load, the 3DFM, sampling, decoding, metrics, figures).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from z3d.eval.runner import EvalConfig
from z3d.utils.timing import StageTimes, collect_times, timed

__all__ = ["TIMINGS_NAME", "DemoConfig", "DemoResult", "demo_scenes_root", "run_demo"]

SCENES_DIR = "scenes"
TIMINGS_NAME = "timings.json"


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """What the demo runs.

    Attributes:
        bundle: a model bundle directory or a shipped name.
        scenes: a dataset root with mined ``test`` scenes (None: the bundle's ``scenes/``).
        protocols: settings to run.
        max_per_scene: sequences per scene and overlap bucket.
        max_scenes_records: records (figures / exports) kept per bucket.
        num_steps: solver steps of DD (and of Z3D when ``z3d_num_steps`` is None).
        num_samples: Z3D samples per target (their spread is the uncertainty map).
        seed: noise seed.
        overwrite: start over in an ``out`` that holds another demo run (else a rerun resumes).
        solver: the ODE solver of DD (and of Z3D when ``z3d_solver`` is None),
            a name of :data:`z3d.diffusion.sampling.SOLVERS`.
        z3d_num_steps: Z3D's steps. Default 4 Euler steps, the fewest that stay within 3 % of
            50 Euler steps in AbsRel and gradient W1 on the held-out rooms, 1→1 and 2→4
            (``docs/sampling.md``), while DD loses AbsRel at 8 steps and keeps 50.
        z3d_solver: Z3D's solver.
    """

    bundle: str = "toy"
    scenes: str | None = None
    protocols: tuple[str, ...] = ("1to1", "2to4")
    max_per_scene: int = 1
    max_scenes_records: int = 2
    num_steps: int = 50
    num_samples: int = 4
    seed: int = 0
    overwrite: bool = False
    solver: str = "euler"
    z3d_num_steps: int | None = 4
    z3d_solver: str | None = "euler"


@dataclass(frozen=True, kw_only=True)
class DemoResult:
    """The tables (per protocol: ``{group: {method: {metric: mean}}}``), every written file, the timings."""

    tables: dict[str, dict]
    files: list[Path]
    timings: dict


def demo_scenes_root(bundle_root: Path) -> Path:
    """The held-out scenes shipped beside a bundle."""
    return bundle_root / SCENES_DIR


def _figures(out: Path, records_dir: Path) -> list[Path]:
    from z3d.eval.export import export_record
    from z3d.eval.figures import gradient_maps, pointcloud_renders, qualitative_grid, uncertainty_map
    from z3d.eval.records import load_record

    records = [load_record(p) for p in sorted(records_dir.glob("*.npz"))]
    if not records:
        return []
    files = [
        qualitative_grid(records, out / "qualitative.png"),
        gradient_maps(records, out / "gradients.png"),
        pointcloud_renders(records, out / "pointclouds.png"),
    ]
    if any(r.std for r in records):
        files.append(uncertainty_map(records, out / "uncertainty.png"))
    for record in records:
        files += export_record(record, out / "exports")
    return files


def run_demo(
    out: str | Path,
    *,
    config: DemoConfig | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> DemoResult:
    """Run the demo into ``out`` (``<protocol>/`` runner outputs + figures); resumable.

    Args:
        out: output directory.
        config: what to run.
        progress: called with ``(protocol, done, total)`` after each sample.
    """
    from z3d.utils.io import write_json_atomic
    from z3d.zoo import resolve_bundle

    config = config or DemoConfig()
    out = Path(out)
    bundle = resolve_bundle(config.bundle)
    scenes = Path(config.scenes) if config.scenes is not None else demo_scenes_root(bundle.root)
    tables, files, loaded = {}, [], {}
    start = time.perf_counter()
    with collect_times() as times:
        for protocol in config.protocols:
            files += _run_protocol(out, protocol, scenes, bundle.root, config, loaded, tables, progress)
    timings = _timings(times, time.perf_counter() - start, config)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / TIMINGS_NAME, timings)
    return DemoResult(tables=tables, files=[*files, out / TIMINGS_NAME], timings=timings)


def _timings(times: StageTimes, total: float, config: DemoConfig) -> dict:
    """Seconds per stage; ``predict/<method>`` includes the ``z3d/*`` stages inside Z3D's call."""
    stages = {k: round(v, 3) for k, v in sorted(times.seconds.items())}
    return {"total_s": round(total, 3), "stages_s": stages, "calls": dict(sorted(times.calls.items())),
            "config": asdict(config)}  # fmt: skip


def _run_protocol(out, protocol, scenes, bundle_root, config, loaded, tables, progress) -> list[Path]:
    """One protocol of the demo: runner rows, the table and the figures; returns the files."""
    from z3d.eval.loading import build_methods, checkpoint_identity, method_sources
    from z3d.eval.methods import METHOD_NAMES
    from z3d.eval.runner import evaluate
    from z3d.eval.tables import summarize

    with timed("load"):
        sources = method_sources(bundle_root, protocol=protocol)
        if sources not in loaded:  # protocols sharing the same models load them once
            loaded[sources] = build_methods(
                sources, num_steps=config.num_steps, num_samples=1, z3d_samples=config.num_samples,
                solver=config.solver, z3d_steps=config.z3d_num_steps, z3d_solver=config.z3d_solver,
            )  # fmt: skip
    methods, backbone = loaded[sources]
    eval_config = EvalConfig(
        protocol=protocol, split="test", max_per_scene=config.max_per_scene,
        save_predictions=config.max_scenes_records, seed=config.seed,
    )  # fmt: skip
    run_dir = out / protocol
    identity = {
        "checkpoint": checkpoint_identity(sources, METHOD_NAMES),
        "num_steps": {"Z3D": config.z3d_num_steps or config.num_steps, "others": config.num_steps},
        "samples": {"Z3D": config.num_samples, "others": 1},
        "solver": {"Z3D": config.z3d_solver or config.solver, "others": config.solver},
    }
    rows = evaluate(
        methods, scenes, run_dir, config=eval_config, backbone=backbone,
        identity=identity, overwrite=config.overwrite,
        progress=None if progress is None else (lambda d, t, p=protocol: progress(p, d, t)),
    )  # fmt: skip
    with timed("tables"):
        tables[protocol] = summarize(rows, run_dir, title=f"demo scenes, {protocol}")
    files = [run_dir / "samples.jsonl", run_dir / "table.md", run_dir / "table.tex"]
    with timed("figures"):
        files += _figures(run_dir / "figures", run_dir / "predictions")
    return files
