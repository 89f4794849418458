"""The methods the evaluation runner compares, behind one interface.

Every method sees one unbatched :class:`~z3d.data.sample.Z3DSample` — the source images, the
source and target cameras (GT intrinsics and poses: the query cameras a user gives) — and
returns raw target depth. Nothing of the targets' images or depth is used, except by the
oracle, which is meant to see the real target images (an upper bound).

**Scale** (DECISIONS §5). Every method gets the same ``scale``: source 0's median GT depth,
the one number Z3D is trained to divide the target translations by. It stands for "the
user knows the scene's metric scale"; the depth metrics align each view by scale and shift
anyway, and the point clouds use the GT target poses, so no method gains from it over another.

Methods:

- ``Z3D`` (:class:`Z3DMethod`): the pipeline, ``num_samples`` samples averaged (their
  per-pixel std is the uncertainty map).
- ``DD`` (:class:`DepthDiffusionMethod`): the pixel-space Depth Diffusion baseline (§10).
- ``LVSM+3DFM`` (:class:`LVSMMethod`): LVSM renders the targets, the 3DFM predicts their
  depth (§12).
- ``Reprojection`` (:class:`ReprojectionMethod`): the 3DFM's source depth z-buffered into
  the targets, holes filled by the nearest observed pixel (§11).
- ``3DFM oracle`` (:class:`OracleMethod`): the 3DFM on the sources *and the real target
  images*, in one sequence; the same arrangement as LVSM+3DFM with a perfect synthesiser.

On request only (``--methods``, :data:`OPTIONAL_METHOD_NAMES`):

- ``Render+3DFM`` (:class:`RenderMethod`): the sources' pixels forward-warped into the
  targets by their 3DFM depth (z-buffered, holes filled by the nearest pixel,
  :func:`z3d.geometry.rays.render_source_views`), then the 3DFM on the sources and these
  renderings, as LVSM+3DFM with a geometric renderer; what ``"rays_render"`` hands Z3D.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, replace
from typing import Protocol

import torch
from torch import nn

from z3d.baselines.depth_diffusion import DepthDiffusionModel
from z3d.baselines.lvsm import LVSMPlus3DFM
from z3d.baselines.reprojection import reproject_to_targets
from z3d.data.sample import Z3DSample, mirror_sample
from z3d.diffusion.sampling import Solver, get_solver
from z3d.geometry.rays import render_source_views
from z3d.model import source_depth_scale
from z3d.pipeline import Z3DPipeline
from z3d.utils.runtime import bf16_supported

__all__ = [
    "METHOD_NAMES",
    "DepthDiffusionMethod",
    "EvalMethod",
    "LVSMMethod",
    "MethodOutput",
    "MirrorAveraged",
    "OPTIONAL_METHOD_NAMES",
    "OracleMethod",
    "RenderMethod",
    "ReprojectionMethod",
    "Z3DMethod",
    "joint_3dfm_depth",
    "scaled_3dfm_depth",
]

Z3D, DD, LVSM, REPROJECTION, ORACLE = "Z3D", "DD", "LVSM+3DFM", "Reprojection", "3DFM oracle"
METHOD_NAMES = (Z3D, DD, LVSM, REPROJECTION, ORACLE)
RENDER = "Render+3DFM"
OPTIONAL_METHOD_NAMES = (RENDER,)  # evaluated only when asked for by name


@dataclass(frozen=True, kw_only=True)
class MethodOutput:
    """A method's target depth in the units of the given scale.

    Attributes:
        depth: the prediction (the mean of the samples for a sampler).
        samples: every sample, when the method drew several (else None).
        rgb: images the method synthesised on the way (LVSM), else None.
        observed: pixels seen by a source (reprojection), else None.
        expected_error: a learnt expected |error| per pixel in the depth's units (Z3D with an
            error head: ``Z3DPrediction.depth_error``), else None.

    Shapes:
        depth [S_tgt, H, W]; samples [N, S_tgt, H, W]; rgb [S_tgt, 3, H, W]; observed,
        expected_error [S_tgt, H, W].
    """

    depth: torch.Tensor
    samples: torch.Tensor | None = None
    rgb: torch.Tensor | None = None
    observed: torch.Tensor | None = None
    expected_error: torch.Tensor | None = None


class EvalMethod(Protocol):
    """What the runner calls: a name, its ODE solver (None: not a sampler), target depth for one sample."""

    name: str
    is_oracle: bool
    solver: str | None

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput: ...


class MirrorAveraged:
    """Any method's depth averaged with its depth of the mirrored sample, flipped back.

    The mirrored sample (:func:`z3d.data.sample.mirror_sample`) is the same scene mirrored
    across x = 0 with every camera mirrored to match, so a method's two predictions estimate the
    same depth from different pixels; their mean is the test-time average the shipped Z3D takes
    through ``Z3DConfig.mirror_average``, here for a baseline (DD, reprojection, ...) so that it
    is compared on equal terms. The samples, synthesised images and coverage stay the unmirrored
    prediction's.
    """

    def __init__(self, method: EvalMethod) -> None:
        self.method = method
        self.name, self.is_oracle, self.solver = method.name, method.is_oracle, method.solver

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput:
        plain = self.method.predict(sample, scale=scale, seed=seed)
        mirrored = self.method.predict(mirror_sample(sample), scale=scale, seed=seed)
        return replace(plain, depth=0.5 * (plain.depth + mirrored.depth.flip(-1)))


def _autocast(device: torch.device, enabled: bool):
    use = enabled and bf16_supported(device)
    return torch.autocast(device.type, dtype=torch.bfloat16) if use else nullcontext()


def scaled_3dfm_depth(backbone: nn.Module, images: torch.Tensor, *, scale: float, bf16: bool) -> torch.Tensor:
    """The 3DFM's depth of one sequence of views, in the units where view 0's median depth is ``scale``.

    Shapes:
        images [S, 3, H, W] -> [S, H, W].
    """
    device = next(backbone.parameters()).device
    with torch.no_grad():
        with _autocast(device, bf16):
            tokens = backbone.encode(images[None].to(device))
        pred = backbone.decode_depth([t.float() for t in tokens.patch_taps()], grid=tokens.grid)
    depth = pred.depth.float().cpu()  # [1, S, H, W]
    return depth[0] * (scale / source_depth_scale(depth, depth > 0)[0])


def joint_3dfm_depth(
    backbone: nn.Module, src_images: torch.Tensor, tgt_images: torch.Tensor, *, scale: float, bf16: bool
) -> torch.Tensor:
    """The 3DFM's depth of ``tgt_images`` seen after the sources, in the units of ``scale``.

    The 3DFM's depth is brought to the caller's units by the ratio of ``scale`` to its own
    median depth of source 0 in the same sequence.

    Shapes:
        src_images [S_src, 3, H, W], tgt_images [S_tgt, 3, H, W] -> [S_tgt, H, W].
    """
    images = torch.cat([src_images, tgt_images])  # [S_src + S_tgt, 3, H, W]
    return scaled_3dfm_depth(backbone, images, scale=scale, bf16=bf16)[src_images.shape[0] :]


class Z3DMethod:
    """Z3D through :class:`~z3d.pipeline.Z3DPipeline` (``num_samples`` averaged).

    ``point_estimate`` overrides the model's ``Z3DConfig.point_estimate`` (None: the model's).
    """

    name, is_oracle = Z3D, False

    def __init__(
        self,
        pipeline: Z3DPipeline,
        *,
        num_steps: int = 50,
        num_samples: int = 1,
        solver: Solver = "euler",
        point_estimate: str | None = None,
    ) -> None:
        self.pipeline, self.num_steps, self.num_samples = pipeline, num_steps, num_samples
        self.solver = get_solver(solver).name
        self.point_estimate = point_estimate

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput:
        src, tgt = sample.sources, sample.targets
        pred = self.pipeline(
            src.images,
            targets_cam_from_world=tgt.cam_from_world,
            targets_K=tgt.K,
            source_cam_from_world=src.cam_from_world,
            metric_scale=scale,
            num_steps=self.num_steps,
            num_samples=self.num_samples,
            seed=seed,
            solver=self.solver,
            # Scoring measures the model on the dataset's own cameras; it never refuses a sample.
            fov_tolerance=None,
            point_estimate=self.point_estimate,
        )
        samples = pred.depth_samples if self.num_samples > 1 else None
        return MethodOutput(depth=pred.depth, samples=samples, expected_error=pred.depth_error)


class DepthDiffusionMethod:
    """The Depth Diffusion baseline (pixel-space log-depth patches)."""

    name, is_oracle = DD, False

    def __init__(
        self,
        model: DepthDiffusionModel,
        *,
        num_steps: int = 50,
        num_samples: int = 1,
        bf16: bool = True,
        solver: Solver = "euler",
    ) -> None:
        self.model, self.num_steps, self.num_samples, self.bf16 = model.eval(), num_steps, num_samples, bf16
        self.solver = get_solver(solver).name

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput:
        src, tgt = sample.sources, sample.targets
        device = self.model.standardizer.mean.device
        gen = torch.Generator(device=device).manual_seed(seed)
        draws = []
        for _ in range(self.num_samples):
            with _autocast(device, self.bf16):
                out = self.model.predict(
                    src.images[None].to(device),
                    src.cam_from_world[:1].to(device),
                    tgt.cam_from_world[None].to(device),
                    scale=torch.tensor([scale], device=device),
                    num_steps=self.num_steps,
                    generator=gen,
                    solver=self.solver,
                    cam_from_world_src=src.cam_from_world[None].to(device),
                    K_src=src.K[None].to(device),
                    K_tgt=tgt.K[None].to(device),
                )
            draws.append(out.depth.float().cpu()[0])  # [S_tgt, H, W]
        samples = torch.stack(draws)  # [N, S_tgt, H, W]
        return MethodOutput(depth=samples.mean(0), samples=samples if self.num_samples > 1 else None)


class LVSMMethod:
    """LVSM renders the target RGB; the 3DFM predicts its depth."""

    name, is_oracle, solver = LVSM, False, None

    def __init__(self, model: LVSMPlus3DFM) -> None:
        self.model = model.eval()

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput:
        del seed  # deterministic
        src, tgt = sample.sources, sample.targets
        device = next(self.model.parameters()).device
        out = self.model(
            src.images[None].to(device),
            src_K=src.K[None].to(device),
            src_cam_from_world=src.cam_from_world[None].to(device),
            tgt_K=tgt.K[None].to(device),
            tgt_cam_from_world=tgt.cam_from_world[None].to(device),
            scale=torch.tensor([scale], device=device),
        )
        return MethodOutput(depth=out.depth.float().cpu()[0], rgb=out.images.float().cpu()[0].clamp(0, 1))


class _SourceDepthMethod:
    """A baseline built on the frozen 3DFM alone: its depth of the sources, in the caller's units."""

    def __init__(self, backbone: nn.Module, *, bf16: bool = True) -> None:
        self.backbone, self.bf16 = backbone.eval(), bf16

    def source_depth(self, sample: Z3DSample, scale: float) -> torch.Tensor:
        """The 3DFM's depth of the sources ``[S_src, H, W]``, source 0's median at ``scale``."""
        return scaled_3dfm_depth(self.backbone, sample.sources.images, scale=scale, bf16=self.bf16)


class ReprojectionMethod(_SourceDepthMethod):
    """The 3DFM's source depth reprojected into the targets with the given cameras."""

    name, is_oracle, solver = REPROJECTION, False, None

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput:
        del seed
        src, tgt = sample.sources, sample.targets
        depth = self.source_depth(sample, scale)  # [S_src, H, W]
        out = reproject_to_targets(
            depth.double(), src.K.double(), src.cam_from_world.double(), tgt.K.double(),
            tgt.cam_from_world.double(),
        )  # fmt: skip
        return MethodOutput(depth=out.depth.float(), observed=out.is_observed)


class RenderMethod(_SourceDepthMethod):
    """The 3DFM on the sources and the targets rendered from them (source pixels warped by their depth)."""

    name, is_oracle, solver = RENDER, False, None

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput:
        del seed
        src, tgt = sample.sources, sample.targets
        rendered, depth_tgt = render_source_views(
            src.images[None], self.source_depth(sample, scale)[None], src.K[None], src.cam_from_world[None],
            tgt.K[None], tgt.cam_from_world[None], translation_scale=torch.ones(1, dtype=torch.float64),
        )  # fmt: skip  # [1, S_tgt, 3, H, W], [1, S_tgt, H, W] (the poses' units)
        out = joint_3dfm_depth(self.backbone, src.images, rendered[0], scale=scale, bf16=self.bf16)
        return MethodOutput(depth=out, rgb=rendered[0].clamp(0, 1), observed=depth_tgt[0] > 0)


class OracleMethod(_SourceDepthMethod):
    """The 3DFM on the real target images (with the sources): an upper bound, not a method."""

    name, is_oracle, solver = ORACLE, True, None

    def predict(self, sample: Z3DSample, *, scale: float, seed: int) -> MethodOutput:
        del seed
        depth = joint_3dfm_depth(
            self.backbone, sample.sources.images, sample.targets.images, scale=scale, bf16=self.bf16
        )
        return MethodOutput(depth=depth)
