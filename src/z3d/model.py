"""The Z3D model: a frozen 3DFM backbone + the DiT denoiser + a token standardiser.

It only *composes* (as ``VGGT`` composes its aggregator and heads). What the paper's
method does, in the order it happens (paper §3.2–3.3, DECISIONS §1–7):

1. Sources are encoded **alone** (all inference will ever have); their patch tokens at
   every DPT tap condition the denoiser.
2. Targets are encoded **jointly with the sources** (source 0 first, so target tokens live
   in the frame source 0 anchors); their patch tokens at the backbone's ``target_tap`` are
   the clean signal ``x0`` (standardised per channel).
3. Each target's 12-d pose relative to source 0, translations divided by source 0's median
   depth, conditions the denoiser through adaLN; with a ray camera conditioning
   (``DiTConfig.camera_conditioning``), every token also gets its patch-centre Plücker ray
   and (``"rays_prior"``) the sources' 3DFM depth reprojected into its patch, in the same
   frame and units (:meth:`Z3DModel.camera_geometry`).
4. Flow matching: ``x_σ = (1-σ) x0 + σ ε``, the denoiser predicts ``ε - x0``.
5. Sampled tokens are de-standardised and decoded by the frozen DPT head, the other taps
   filled by ``fill`` (DECISIONS §2; ``"rendered"``: the 3DFM's tokens of the rendered target
   view, :func:`render_target_taps`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, get_args

import torch
from torch import nn

from z3d.backbones.base import FILL_MODES, TokenBackbone, fill_taps
from z3d.diffusion.dit import DiTConfig
from z3d.diffusion.flow_model import FrozenEncoderFlowModel
from z3d.diffusion.schedules import (
    FlowMatchingConfig,
)
from z3d.geometry.cameras import pose_vector_12d
from z3d.geometry.rays import (
    patch_plucker_rays,
    render_source_views,
    reprojected_depth,
    reprojection_prior,
    warp_source_indices,
)
from z3d.heads.error import ErrorHead, ErrorHeadConfig
from z3d.heads.refine import DepthRefiner, DepthRefinerConfig
from z3d.utils.shapes import check_shapes

# The DPT taps other than ``target_tap`` when decoding: a tap fill (DECISIONS §2), or
# ``"rendered"``, the 3DFM's own taps of the target view rendered from the sources (only with
# ``camera_conditioning="rays_render"``; an inference choice, the training loss refuses it).
Z3DFill = Literal["replicate", "zeros", "source_mean", "rendered"]
assert set(get_args(Z3DFill)) == {*FILL_MODES, "rendered"}
# The depth a pipeline call reports (an inference choice on a trained model, like the fill):
# ``"samples"``, the mean of its samples (the paper's); ``"conditional_mean"``, the denoiser's
# clean estimate at σ = 1 decoded, E[x0 | sources, pose] (the flow objective's minimiser there),
# the samples kept for the per-pixel spread.
Z3DPointEstimate = Literal["samples", "conditional_mean"]


def check_point_estimate(value: str, *, field: str = "point_estimate") -> Z3DPointEstimate:
    """``value`` if it names a :data:`Z3DPointEstimate`, else a ``ValueError`` naming ``field``."""
    known = get_args(Z3DPointEstimate)
    if value not in known:
        raise ValueError(f"{field}: unknown {value!r} (known: {', '.join(known)})")
    return value  # type: ignore[return-value]


@dataclass(frozen=True, kw_only=True)
class Z3DConfig:
    """The Z3D model (the backbone's own config travels with the backbone's weights).

    Attributes:
        backbone_arch: registry name of the backbone family (``z3d.backbones.registry``).
        dit: the denoiser; its width and tap count must match the backbone's tokens.
        flow: flow-matching training and sampling settings.
        fill: how the DPT taps other than ``target_tap`` are filled when decoding (``Z3DFill``).
        seen_tolerance: ``None`` (the paper: the decoded depth as it is), or a relative
            tolerance: where a source's 3DFM depth, z-buffered into the target, lands on a
            pixel and a sample's depth there is within this fraction of it, the sample takes
            the reprojected depth (:func:`keep_seen_depth`; an inference choice on a trained
            model, like ``fill``).
        point_estimate: what a pipeline call reports as depth (``Z3DPointEstimate``):
            ``"samples"`` (the paper: the mean of the samples) or ``"conditional_mean"``
            (the decoded clean estimate of the sampler's first evaluation, at σ = 1).
        mirror_average: average the point estimate with that of the mirrored world (source
            images flipped horizontally, every camera mirrored with them:
            :func:`z3d.geometry.cameras.mirror_cam_from_world`), flipped back: a second 3DFM
            pass and, for the conditional mean, one more denoiser evaluation (an inference
            choice on a trained model, like ``fill``; off: the paper).
        error_head: ``None`` (the paper), or a learnt per-pixel error scale of the conditional
            mean (:class:`z3d.heads.error.ErrorHead`, trained after the denoiser on its frozen
            outputs, :mod:`z3d.probes.error_task`); read only with ``point_estimate=
            "conditional_mean"``, and with its default two token inputs only on a
            ``dit.camera_conditioning="rays_render"`` model (the rendered view's tokens).
        refiner: ``None`` (the paper), or a learnt pixel-space correction of the conditional
            mean's log depth (:class:`z3d.heads.refine.DepthRefiner`, trained after the
            denoiser on its frozen outputs with the error head, :mod:`z3d.probes.error_task`);
            it reads what the error head reads, applies before the error head (whose expected
            error is then the refined depth's) and, like it, only to the conditional mean.
    """

    backbone_arch: str = "vggt"
    dit: DiTConfig
    flow: FlowMatchingConfig = field(default_factory=FlowMatchingConfig)
    fill: Z3DFill = "replicate"
    seen_tolerance: float | None = None
    point_estimate: Z3DPointEstimate = "samples"
    mirror_average: bool = False
    error_head: ErrorHeadConfig | None = None
    refiner: DepthRefinerConfig | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.mirror_average, bool):
            raise ValueError(f"Z3DConfig.mirror_average: expected true or false, got {self.mirror_average!r}")
        if self.seen_tolerance is not None and not (
            isinstance(self.seen_tolerance, int | float)
            and not isinstance(self.seen_tolerance, bool)
            and 0 < self.seen_tolerance < float("inf")
        ):
            raise ValueError(
                f"Z3DConfig.seen_tolerance: expected None or a number > 0, got {self.seen_tolerance!r}"
            )
        check_point_estimate(self.point_estimate, field="Z3DConfig.point_estimate")
        if self.fill == "rendered" and self.dit.camera_conditioning != "rays_render":
            raise ValueError(
                f"Z3DConfig.fill 'rendered' needs dit.camera_conditioning 'rays_render' "
                f"(got {self.dit.camera_conditioning!r}): only that model renders its target views"
            )
        for name in ("error_head", "refiner"):
            head = getattr(self, name)
            if head is None:
                continue
            if self.dit.camera_conditioning != "rays_render" and head.num_token_inputs == 2:
                raise ValueError(
                    f"Z3DConfig.{name}: num_token_inputs 2 reads the rendered view's tokens, which "
                    f"only dit.camera_conditioning 'rays_render' has (got {self.dit.camera_conditioning!r})"
                )
            if head.token_dim != self.dit.in_dim:
                raise ValueError(
                    f"Z3DConfig.{name}.token_dim {head.token_dim} != the denoiser's token dim {self.dit.in_dim}"
                )


def source_depth_scale(depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Median valid depth of each sample's source 0 (DECISIONS §5); ``[B, S, H, W]`` -> ``[B]``."""
    scales = []
    for d, v in zip(depth[:, 0], valid[:, 0]):
        values = d[v & (d > 0) & torch.isfinite(d)]
        if values.numel() == 0:
            raise ValueError("source depth: source view 0 has no valid depth to set the pose scale")
        scales.append(values.median())
    return torch.stack(scales)


def keep_seen_depth(samples: torch.Tensor, reprojected: torch.Tensor, tolerance: float) -> torch.Tensor:
    """Each sample's depth, with the sources' reprojected depth where the two agree.

    A target pixel that a source point lands on (``reprojected > 0``) keeps the reprojected
    depth when the sample's depth is within ``tolerance`` of it, relatively
    (``|d - r| <= tolerance * r``): the sample already put the surface the source sees there,
    and the source's own 3DFM depth of it is sharper than a second reading through the head.
    Where they disagree (the source's point is hidden in the target, or shows through a crack
    of a nearer surface) and where no point landed, the sample's depth is kept.

    Shapes:
        samples [N, S_tgt, H, W], reprojected [S_tgt, H, W] (0 where nothing landed) -> [N, S_tgt, H, W].
    """
    check_shapes(samples=(samples, "N S H W"), reprojected=(reprojected, "S H W"))
    r = reprojected.to(samples.dtype)[None]  # [1, S_tgt, H, W]
    agree = (r > 0) & torch.isfinite(r) & ((samples - r).abs() <= tolerance * r)
    return torch.where(agree, r, samples)


def relative_pose12(
    cam_from_world_src0: torch.Tensor, cam_from_world_tgt: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """12-d pose of every target relative to source 0, translations divided by ``scale`` [B].

    Shapes:
        cam_from_world_src0 [B, 4, 4], cam_from_world_tgt [B, S_tgt, 4, 4] -> [B, S_tgt, 12].
    """
    check_shapes(src0=(cam_from_world_src0, "B 4 4"), tgt=(cam_from_world_tgt, "B S 4 4"), scale=(scale, "B"))
    pose = pose_vector_12d(
        cam_from_world_tgt.double(),
        cam_from_world_src0[:, None].double(),
        translation_scale=(1.0 / scale.double())[:, None],
    )
    return pose.float()  # [B, S_tgt, 12]


def ray_conditioning(
    dit: DiTConfig,
    *,
    patch_size: int,
    cam_from_world_src: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    K_tgt: torch.Tensor,
    pose_scale: torch.Tensor,
    grid: tuple[int, int],
    source_depth: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The per-token rays (and, from ``"rays_prior"`` on, the reprojection prior) of a ray conditioning.

    What every denoiser over a patch grid can be given, whatever its tokens are (Z3D's 3DFM
    tokens, DD's depth patches): each target token's and source token's patch-centre Plücker
    ray in source 0's frame with translations divided by ``pose_scale`` (as the 12-d pose),
    and for ``"rays_prior"`` and after it the sources' depth reprojected into every
    target patch, rescaled so that source 0's median is 1 (the reprojection baseline's
    scaling, DECISIONS §5), with its coverage.

    Returns:
        ``(target features, source rays, reprojected target depth or None)``; the target
        features are the rays, then the prior when the conditioning has one.

    Shapes:
        cam_from_world_src [B, S_src, 4, 4], K_src [B, S_src, 3, 3], cam_from_world_tgt
        [B, S_tgt, 4, 4], K_tgt [B, S_tgt, 3, 3], pose_scale [B], source_depth [B, S_src, H, W]
        -> [B, S_tgt, P, 6 (+ prior)], [B, S_src, P, 6], [B, S_tgt, H, W].
    """
    if dit.camera_conditioning == "pose12":
        raise ValueError("ray_conditioning: camera_conditioning='pose12' has no per-token rays")
    inv_scale = 1.0 / pose_scale.double()
    ref = cam_from_world_src[:, 0]
    rays = dict(grid=grid, patch_size=patch_size, translation_scale=inv_scale)
    tgt_rays = patch_plucker_rays(cam_from_world_tgt, K_tgt, ref, **rays)  # [B, S_tgt, P, 6]
    src_rays = patch_plucker_rays(cam_from_world_src, K_src, ref, **rays)  # [B, S_src, P, 6]
    if dit.camera_conditioning == "rays":
        return tgt_rays, src_rays, None
    if source_depth is None:
        raise ValueError(
            f"source_depth: camera_conditioning={dit.camera_conditioning!r} needs the source depth"
        )
    median0 = source_depth_scale(source_depth.float(), source_depth > 0)  # [B]
    depth_n = source_depth.float() / median0[:, None, None, None]  # source 0's median = 1
    depth_tgt = reprojected_depth(
        depth_n, K_src, cam_from_world_src, K_tgt, cam_from_world_tgt, translation_scale=inv_scale
    )  # [B, S_tgt, H, W]
    prior = reprojection_prior(depth_tgt, grid=grid, patch_size=patch_size, cells=dit.prior_cells)
    target = torch.cat([tgt_rays, prior.to(tgt_rays.device)], dim=-1)  # [B, S_tgt, P, 6 + prior]
    return target, src_rays, depth_tgt


def with_rendered_view(
    target: torch.Tensor,
    rendered: torch.Tensor,
    depth_tgt: torch.Tensor,
    *,
    grid: tuple[int, int],
    patch_size: int,
) -> torch.Tensor:
    """``"rays_render"``'s target features: the rays and prior, the rendered view's token, its coverage.

    ``rendered`` is the rendered target view's token (standardised as the denoiser's signal:
    Z3D's 3DFM token, DD's depth patch); the coverage is the share of the patch's pixels that a
    warped source pixel landed on (the prior's coverage of one cell per patch).

    Shapes:
        target [B, S_tgt, P, G], rendered [B, S_tgt, P, C], depth_tgt [B, S_tgt, H, W]
        -> [B, S_tgt, P, G + C + 1].
    """
    coverage = reprojection_prior(depth_tgt, grid=grid, patch_size=patch_size, cells=1)[
        ..., 1:
    ]  # [B, S_tgt, P, 1]
    return torch.cat([target, rendered.to(target.dtype), coverage.to(target.dtype)], dim=-1)


@torch.no_grad()
def encode_source_tokens(
    backbone: TokenBackbone, src_images: torch.Tensor
) -> tuple[list[torch.Tensor], tuple[int, int]]:
    """Source patch tokens at every tap, the sources encoded **alone** (all inference has).

    Shapes:
        src_images [B, S_src, 3, H, W] -> L x [B, S_src, P, C] (float32), grid (h, w).
    """
    tokens = backbone.encode(src_images)
    return [t.float() for t in tokens.patch_taps()], tokens.grid


@torch.no_grad()
def encode_target_tokens(
    backbone: TokenBackbone, src_images: torch.Tensor, tgt_images: torch.Tensor
) -> torch.Tensor:
    """Target patch tokens at ``target_tap``, encoded **jointly after the sources** (source 0 first,
    so the targets live in the frame source 0 anchors).

    Shapes:
        src_images [B, S_src, 3, H, W], tgt_images [B, S_tgt, 3, H, W] -> [B, S_tgt, P, C] (float32).
    """
    num_src = src_images.shape[1]
    tokens = backbone.encode(torch.cat([src_images, tgt_images], dim=1))  # [B, S_src + S_tgt, ...]
    return tokens.patch_taps()[backbone.target_tap][:, num_src:].float()


def render_target_views(
    source_images: torch.Tensor,
    source_depth: torch.Tensor,
    *,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    pose_scale: torch.Tensor,
) -> torch.Tensor:
    """Each target view rendered from the sources (on the CPU), as ``rays_render`` renders it.

    :func:`z3d.geometry.rays.render_source_views` with the prior's normalisation: the source
    depth rescaled so that source 0's median is 1, translations divided by ``pose_scale``.

    Shapes:
        source_images [B, S_src, 3, H, W], source_depth [B, S_src, H, W] (any units), K_src
        [B, S_src, 3, 3], cam_from_world_src [B, S_src, 4, 4], K_tgt [B, S_tgt, 3, 3],
        cam_from_world_tgt [B, S_tgt, 4, 4], pose_scale [B] -> [B, S_tgt, 3, H, W] float32.
    """
    depth = source_depth.float().cpu()
    median0 = source_depth_scale(depth, depth > 0)  # [B]
    rendered, _ = render_source_views(
        source_images.float().cpu(), depth / median0[:, None, None, None], K_src.cpu(), cam_from_world_src.cpu(),
        K_tgt.cpu(), cam_from_world_tgt.cpu(), translation_scale=1.0 / pose_scale.double().cpu(),
    )  # fmt: skip
    return rendered


@torch.no_grad()
def render_target_taps(
    backbone: TokenBackbone, source_images: torch.Tensor, source_depth: torch.Tensor, **cameras: torch.Tensor
) -> list[torch.Tensor]:
    """Each target view rendered from the sources, encoded after them: its tokens at every tap.

    The sources' pixels are forward-warped into every target camera by the 3DFM's source
    depth (:func:`z3d.geometry.rays.render_source_views`: z-buffered, holes filled by the
    nearest pixel; the depth rescaled so that source 0's median is 1, translations divided by
    ``pose_scale``, as the prior; :func:`render_target_views`, whose keywords ``cameras`` are:
    ``K_src``, ``cam_from_world_src``, ``K_tgt``, ``cam_from_world_tgt``, ``pose_scale``), and
    the renderings are encoded as targets are (jointly after the sources, source 0 first).

    Shapes:
        source_images [B, S_src, 3, H, W], source_depth [B, S_src, H, W] (any units), K_src
        [B, S_src, 3, 3], cam_from_world_src [B, S_src, 4, 4], K_tgt [B, S_tgt, 3, 3],
        cam_from_world_tgt [B, S_tgt, 4, 4], pose_scale [B] -> L x [B, S_tgt, P, C] (float32).
    """
    device = next(backbone.parameters()).device
    rendered = render_target_views(source_images, source_depth, **cameras)  # [B, S_tgt, 3, H, W]
    num_src = source_images.shape[1]
    tokens = backbone.encode(torch.cat([source_images.to(device), rendered.to(device)], dim=1))
    return [t[:, num_src:].float() for t in tokens.patch_taps()]


@torch.no_grad()
def render_target_tokens(
    backbone: TokenBackbone, source_images: torch.Tensor, source_depth: torch.Tensor, **cameras
):
    """``"rays_render"``'s tokens: :func:`render_target_taps` at ``target_tap`` (the same keywords).

    Shapes:
        as :func:`render_target_taps` -> [B, S_tgt, P, C] (float32).
    """
    return render_target_taps(backbone, source_images, source_depth, **cameras)[backbone.target_tap]


class Z3DModel(FrozenEncoderFlowModel):
    """Frozen backbone + trainable denoiser + token statistics.

    Args:
        config: the model configuration.
        backbone: a frozen 3DFM implementing :class:`TokenBackbone`.
    """

    config: Z3DConfig

    def __init__(self, config: Z3DConfig, backbone: nn.Module):
        if not isinstance(backbone, TokenBackbone):
            raise TypeError(f"Z3DModel: {type(backbone).__name__} does not implement TokenBackbone")
        if config.dit.in_dim != backbone.token_dim or config.dit.source_dim != backbone.token_dim:
            raise ValueError(
                f"Z3DConfig.dit: token_dim {config.dit.in_dim} / tap_dim {config.dit.source_dim} must equal "
                f"the backbone's token_dim {backbone.token_dim}"
            )
        if config.dit.num_taps != len(backbone.tap_layers):
            raise ValueError(
                f"Z3DConfig.dit.num_taps {config.dit.num_taps} != backbone taps {len(backbone.tap_layers)}"
            )
        super().__init__(config, backbone, token_dim=backbone.token_dim)
        for name in ("error_head", "refiner"):
            head = getattr(config, name)
            if head is not None and head.patch_size != backbone.patch_size:
                raise ValueError(
                    f"Z3DConfig.{name}.patch_size {head.patch_size} != the backbone's patch size "
                    f"{backbone.patch_size}"
                )
        self.error_head = None if config.error_head is None else ErrorHead(config.error_head)
        self.refiner = None if config.refiner is None else DepthRefiner(config.refiner)

    @torch.no_grad()
    def camera_geometry(
        self,
        *,
        cam_from_world_src: torch.Tensor,
        K_src: torch.Tensor,
        cam_from_world_tgt: torch.Tensor,
        K_tgt: torch.Tensor,
        pose_scale: torch.Tensor,
        grid: tuple[int, int],
        source_depth: torch.Tensor | None = None,
        source_taps: Sequence[torch.Tensor] | None = None,
        source_images: torch.Tensor | None = None,
        render_tokens: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Per-token camera features of the targets and the sources for the DiT's conditioning.

        Rays are in source 0's frame with translations divided by ``pose_scale`` (as the
        12-d pose). The prior reprojects the 3DFM's source depth, rescaled so that source 0's
        median is 1 in those units (the reprojection baseline's scaling, DECISIONS §5).

        Args:
            cam_from_world_src, cam_from_world_tgt: poses of the sources and targets (one world).
            K_src, K_tgt: their intrinsics in pixels of the backbone's input images.
            pose_scale: source 0's median depth in the poses' units, per sample.
            grid: the patch grid.
            source_depth: the 3DFM's depth of the sources (any units; ``"rays_prior"`` and after).
            source_taps: the sources' patch tokens of every tap (``"rays_warp"``: its warped
                tokens are the ``target_tap`` ones, standardised as the target tokens are).
            source_images: the sources' RGB in [0, 1] (``"rays_render"`` without ``render_tokens``:
                the target views are rendered from them and encoded, :func:`render_target_tokens`).
            render_tokens: the rendered target views' raw ``target_tap`` tokens, when already
                computed (a feature cache).

        Returns:
            ``(target_geometry, source_geometry)``; ``(None, None)`` for ``"pose12"``.

        Shapes:
            cam_from_world_src [B, S_src, 4, 4], K_src [B, S_src, 3, 3], cam_from_world_tgt
            [B, S_tgt, 4, 4], K_tgt [B, S_tgt, 3, 3], pose_scale [B], source_depth [B, S_src, H, W]
            -> [B, S_tgt, P, G_tgt], [B, S_src, P, G_src].
        """
        dit = self.config.dit
        if dit.camera_conditioning == "pose12":
            return None, None
        patch = self.backbone.patch_size
        target, src_rays, depth_tgt = ray_conditioning(
            dit, patch_size=patch, cam_from_world_src=cam_from_world_src, K_src=K_src,
            cam_from_world_tgt=cam_from_world_tgt, K_tgt=K_tgt, pose_scale=pose_scale, grid=grid,
            source_depth=source_depth,
        )  # fmt: skip
        if dit.camera_conditioning == "rays_warp":
            if source_taps is None:
                raise ValueError("source_taps: camera_conditioning='rays_warp' needs the source tokens")
            index, valid = warp_source_indices(
                depth_tgt, K_tgt, cam_from_world_tgt, K_src, cam_from_world_src,
                grid=grid, patch_size=patch, translation_scale=1.0 / pose_scale.double(),
            )  # fmt: skip  # [B, S_tgt, P]
            tokens = source_taps[self.backbone.target_tap]  # [B, S_src, P, C]
            flat = self.standardized_on_cpu(tokens).flatten(1, 2)  # [B, S_src*P, C]
            B, S_tgt, P = index.shape
            warped = torch.gather(flat, 1, index.reshape(B, S_tgt * P, 1).expand(-1, -1, flat.shape[-1]))
            warped = warped.reshape(B, S_tgt, P, -1) * valid[..., None]  # [B, S_tgt, P, C]
            target = torch.cat([target, warped.to(target.dtype), valid[..., None].to(target.dtype)], dim=-1)
        elif dit.camera_conditioning == "rays_render":
            if render_tokens is None:
                if source_images is None:
                    raise ValueError(
                        "source_images: camera_conditioning='rays_render' needs the source images"
                    )
                render_tokens = render_target_tokens(
                    self.backbone, source_images, source_depth, K_src=K_src, cam_from_world_src=cam_from_world_src,
                    K_tgt=K_tgt, cam_from_world_tgt=cam_from_world_tgt, pose_scale=pose_scale,
                )  # fmt: skip  # [B, S_tgt, P, C]
            target = with_rendered_view(
                target, self.standardized_on_cpu(render_tokens), depth_tgt, grid=grid, patch_size=patch
            )  # fmt: skip
        return target, src_rays

    @torch.no_grad()
    def decode(
        self,
        target_tokens: torch.Tensor,
        *,
        grid: tuple[int, int],
        sources: Sequence[torch.Tensor] | None = None,
        fill: Z3DFill | None = None,
        rendered_taps: Sequence[torch.Tensor] | None = None,
    ):
        """Depth (+conf) ``[B, S_tgt, H, W]`` from target tokens at ``target_tap`` via the frozen DPT head.

        Args:
            target_tokens: raw (de-standardised) tokens at ``target_tap``.
            grid: the patch grid.
            sources: the sources' tokens of every tap (``fill="source_mean"``).
            fill: overrides the config's.
            rendered_taps: the rendered target views' tokens of every tap
                (:func:`render_target_taps`; ``fill="rendered"``), broadcast over ``B``.

        Shapes:
            target_tokens [B, S_tgt, P, C], sources L x [B, S_src, P, C], rendered_taps
            L x [1 or B, S_tgt, P, C].
        """
        fill = fill or self.config.fill
        target_tap, num_taps = self.backbone.target_tap, len(self.backbone.tap_layers)
        if fill == "rendered":
            if rendered_taps is None or len(rendered_taps) != num_taps:
                raise ValueError(f"fill='rendered' needs the rendered views' tokens of all {num_taps} taps")
            B = target_tokens.shape[0]
            taps = [t.to(target_tokens).expand(B, *t.shape[1:]) for t in rendered_taps]
            taps[target_tap] = target_tokens
        else:
            taps = fill_taps({target_tap: target_tokens}, num_taps=num_taps, fill=fill, source_taps=sources)
        return self.backbone.decode_depth(taps, grid=grid)
