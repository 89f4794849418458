"""Building the evaluated methods from a checkpoint: a model bundle, a bundled name, or a pipeline.

``--checkpoint`` of ``z3d eval`` is one of:

- a bundle directory (:mod:`z3d.zoo`) or the name of a shipped one (``toy``): its backbone is
  loaded once and shared; Z3D and DD use the model of the protocol's stage (``*_1to1`` for
  1→1, ``*_2to4`` for 2→4, falling back to the other stage when one is missing), LVSM the
  bundle's ``lvsm/``;
- a Z3D pipeline directory (``z3d train z3d``'s ``model/``): Z3D, reprojection and the oracle
  with its backbone; DD and LVSM come from ``--dd`` / ``--lvsm`` when given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torch import nn

from z3d.diffusion.sampling import get_solver
from z3d.eval.methods import (
    DD,
    LVSM,
    METHOD_NAMES,
    OPTIONAL_METHOD_NAMES,
    ORACLE,
    RENDER,
    REPROJECTION,
    Z3D,
    DepthDiffusionMethod,
    EvalMethod,
    LVSMMethod,
    MirrorAveraged,
    OracleMethod,
    RenderMethod,
    ReprojectionMethod,
    Z3DMethod,
)
from z3d.model import check_point_estimate

__all__ = ["MethodSources", "build_methods", "checkpoint_identity", "method_sources"]


@dataclass(frozen=True, kw_only=True)
class MethodSources:
    """Where each model comes from (None: not available)."""

    backbone: Path
    z3d: Path | None
    dd: Path | None
    lvsm: Path | None


def _stage_key(models: dict[str, Path], family: str, protocol: str) -> Path | None:
    order = ("1to1", "2to4") if protocol == "1to1" else ("2to4", "1to1")
    for stage in order:
        if f"{family}_{stage}" in models:
            return models[f"{family}_{stage}"]
    return None


def method_sources(
    checkpoint: str | Path, *, protocol: str, dd: Path | None = None, lvsm: Path | None = None
) -> MethodSources:
    """Resolve ``checkpoint`` (+ explicit ``dd`` / ``lvsm`` directories) to model directories."""
    from z3d.zoo import BUNDLE_NAME, NAMED_BUNDLES, read_bundle, resolve_bundle, resolve_pipeline

    path = Path(checkpoint)
    if (path / BUNDLE_NAME).is_file() or (not path.exists() and str(checkpoint) in NAMED_BUNDLES):
        bundle = resolve_bundle(checkpoint) if not (path / BUNDLE_NAME).is_file() else read_bundle(path)
        return MethodSources(
            backbone=bundle.backbone_dir,
            z3d=_stage_key(bundle.models, "z3d", protocol),
            dd=dd or _stage_key(bundle.models, "dd", protocol),
            lvsm=lvsm or bundle.models.get("lvsm"),
        )
    pipeline_dir, backbone_dir = resolve_pipeline(checkpoint)
    return MethodSources(backbone=backbone_dir, z3d=pipeline_dir, dd=dd, lvsm=lvsm)


def checkpoint_identity(sources: MethodSources, names: tuple[str, ...]) -> dict[str, str]:
    """Digest of each model the methods ``names`` use (the backbone always): a run's checkpoint."""
    from z3d.eval.runner import model_digest

    used = {"backbone": sources.backbone, "z3d": sources.z3d if Z3D in names else None,
            "dd": sources.dd if DD in names else None, "lvsm": sources.lvsm if LVSM in names else None}  # fmt: skip
    return {role: model_digest(directory) for role, directory in used.items() if directory is not None}


def build_methods(
    sources: MethodSources,
    *,
    names: tuple[str, ...] = METHOD_NAMES,
    num_steps: int = 50,
    num_samples: int = 1,
    z3d_samples: int | None = None,
    device: str = "cpu",
    solver: str = "euler",
    z3d_steps: int | None = None,
    z3d_solver: str | None = None,
    z3d_point_estimate: str | None = None,
    mirror_average: tuple[str, ...] = (),
) -> tuple[list[EvalMethod], nn.Module]:
    """Load the requested methods (sharing one backbone); returns them and the backbone.

    ``num_samples`` are averaged per target by Z3D and DD; ``z3d_samples`` overrides Z3D's
    (the demo draws several for its uncertainty map and one for DD). Z3D and DD sample with
    ``num_steps`` steps of ``solver`` (:data:`z3d.diffusion.sampling.SOLVERS`);
    ``z3d_steps`` / ``z3d_solver`` override Z3D's (the demo's few-step Z3D beside a 50-step DD);
    ``z3d_point_estimate`` overrides the model's ``Z3DConfig.point_estimate``;
    ``mirror_average`` names the baselines averaged with their mirrored prediction
    (:class:`~z3d.eval.methods.MirrorAveraged`; Z3D's is its ``Z3DConfig.mirror_average``).

    Raises:
        ValueError: an unknown method name, or a requested method whose model is missing.
    """
    from z3d.backbones.checkpoint import load_pretrained
    from z3d.baselines.depth_diffusion import load_depth_diffusion
    from z3d.baselines.lvsm import LVSMPlus3DFM, load_lvsm
    from z3d.pipeline import Z3DPipeline

    for name in (solver, z3d_solver or solver):
        get_solver(name)  # an unknown solver fails before any model is loaded
    if z3d_point_estimate is not None:
        check_point_estimate(z3d_point_estimate)  # before any model is loaded
    known = METHOD_NAMES + OPTIONAL_METHOD_NAMES
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"methods: unknown {unknown} (known: {', '.join(known)})")
    if Z3D in mirror_average:
        raise ValueError(
            "mirror average: Z3D's is its model's Z3DConfig.mirror_average (z3d bundle --z3d-mirror-average)"
        )
    unasked = [n for n in mirror_average if n not in names]
    if unasked:
        raise ValueError(f"mirror average: {unasked} not among the methods evaluated ({', '.join(names)})")
    needs = {Z3D: sources.z3d, DD: sources.dd, LVSM: sources.lvsm}
    missing = [n for n in names if n in needs and needs[n] is None]
    if missing:
        raise ValueError(
            f"methods: no model for {missing} in the checkpoint (pass --dd / --lvsm, or leave them out "
            "with --methods)"
        )
    backbone = load_pretrained(sources.backbone, device=device).requires_grad_(False)
    methods: list[EvalMethod] = []
    for name in names:
        if name == Z3D:
            pipeline = Z3DPipeline.from_pretrained(sources.z3d, device=device, backbone=backbone)
            z3d_n = num_samples if z3d_samples is None else z3d_samples
            methods.append(
                Z3DMethod(
                    pipeline,
                    num_steps=z3d_steps or num_steps,
                    num_samples=z3d_n,
                    solver=z3d_solver or solver,
                    point_estimate=z3d_point_estimate,
                )  # fmt: skip
            )
        elif name == DD:
            model = load_depth_diffusion(sources.dd, backbone=backbone, device=device)
            methods.append(
                DepthDiffusionMethod(model, num_steps=num_steps, num_samples=num_samples, solver=solver)
            )
        elif name == LVSM:
            methods.append(LVSMMethod(LVSMPlus3DFM(load_lvsm(sources.lvsm, device=device), backbone)))
        elif name == REPROJECTION:
            methods.append(ReprojectionMethod(backbone))
        elif name == ORACLE:
            methods.append(OracleMethod(backbone))
        elif name == RENDER:
            methods.append(RenderMethod(backbone))
        if name in mirror_average:
            methods[-1] = MirrorAveraged(methods[-1])
    return methods, backbone
