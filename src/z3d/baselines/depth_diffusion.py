"""Depth Diffusion (DD) baseline (paper §4 "Baselines", DECISIONS §10).

Z3D's architecture with the output space changed: the same DiT denoiser, the same flow
matching and the same shift rule, but what is diffused is the target view's *depth* in
pixel space instead of its 3DFM tokens, and what conditions it is the *source depth*
instead of the source tokens. No 3DFM token ever reaches the denoiser.

What happens, in order:

1. The frozen 3DFM predicts the source depth (sources encoded alone, all inference has).
   Each map becomes ``log(depth / m)``, ``m`` the median of source 0's predicted depth, and
   is cut into ``patch_size x patch_size`` patches (14 x 14 for VGGT): one cross-attention
   "tap" of ``patch_size²`` channels per view (a second tap carries the log-confidence
   when ``condition="depth_conf"``).
2. The clean signal ``x0`` is the 3DFM's own depth of the target view (targets encoded
   jointly after the sources, source 0 first, the arrangement Z3D takes its target tokens
   from), as ``log(depth / m)`` with ``m`` source 0's median depth *of the same joint run*,
   patchified the same way and standardised per channel (:class:`TokenStandardizer`).
3. The target poses condition the denoiser exactly as in Z3D (12-d pose relative to source
   0, translations divided by source 0's median depth; :func:`z3d.model.relative_pose12`).
4. Flow matching: ``x_σ = (1-σ) x0 + σ ε``, target ``ε - x0``, shift ``α = sqrt(m / 4096)``
   with ``m = S_tgt · P · patch_size²`` of the tensor actually diffused.
5. A sample is de-standardised, un-patchified and exponentiated:
   ``depth = scale · exp(x0)``, where ``scale`` is source 0's median depth in whatever units
   the caller wants the output in (the 3DFM's by default).

Log-ratios are unit-free, so the same network serves metric and relative-depth data.

With ``dit.camera_conditioning="rays_render"`` every target token is also handed the 3DFM's
depth of the target view *rendered* from the sources (their pixels forward-warped by their
3DFM depth, :func:`z3d.geometry.rays.render_source_views`, encoded after the sources as the
targets are), as a log-ratio patch standardised as ``x0`` — the non-Z3D-specific part of
Z3D's ``rays_render``: a depth map, never a 3DFM token. With ``prediction="sample"`` and
``warp_residual`` the denoiser predicts the clean patches as a correction of it, so the
untrained model returns the Render+3DFM depth.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import torch
from einops import rearrange
from torch import nn

from z3d.backbones.base import TokenBackbone
from z3d.diffusion.dit import CameraConditioning, DiTConfig
from z3d.diffusion.flow_model import FrozenEncoderFlowModel
from z3d.diffusion.sampling import Solver
from z3d.diffusion.schedules import (
    FlowMatchingConfig,
)
from z3d.model import (
    ray_conditioning,
    relative_pose12,
    render_target_views,
    source_depth_scale,
    with_rendered_view,
)
from z3d.utils.config import config_from_dict, config_to_dict
from z3d.utils.io import CONFIG_NAME, WEIGHTS_NAME, atomic_dir, read_json_object
from z3d.utils.shapes import check_shapes

ConfigT = TypeVar("ConfigT")

__all__ = [
    "DDCondition",
    "DD_CAMERA_CONDITIONINGS",
    "DepthCondition",
    "DepthDiffusionConfig",
    "DepthDiffusionModel",
    "DepthDiffusionPrediction",
    "dd_dit_config",
    "depth_to_patches",
    "load_depth_diffusion",
    "patches_to_depth",
    "patchify",
    "read_model_dir",
    "save_depth_diffusion",
    "save_model_dir",
    "unpatchify",
]

DDCondition = Literal["depth", "depth_conf"]
_NUM_TAPS: dict[str, int] = {"depth": 1, "depth_conf": 2}
# The camera conditionings DD can take: Z3D's, less the warped 3DFM token (Z3D-specific).
DD_CAMERA_CONDITIONINGS: tuple[str, ...] = ("pose12", "rays", "rays_prior", "rays_render")


# -- patches ---------------------------------------------------------------------------------
def patchify(x: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Cut images into non-overlapping patches, row-major over the grid.

    Each patch is flattened row-major over its pixels with the channels innermost, so a
    ``C = 1`` patch is its ``patch_size x patch_size`` block read like text.

    Args:
        x: images, channels first.
        patch_size: patch side ``p``; ``H`` and ``W`` must be multiples of it.

    Returns:
        The patches.

    Shapes:
        x ``[..., C, H, W]`` -> ``[..., h*w, p*p*C]`` with ``h = H/p``, ``w = W/p``.
    """
    H, W = x.shape[-2:]
    if patch_size < 1 or H % patch_size or W % patch_size:
        raise ValueError(f"patchify: image size {(H, W)} is not a multiple of patch_size={patch_size}")
    return rearrange(x, "... c (h p1) (w p2) -> ... (h w) (p1 p2 c)", p1=patch_size, p2=patch_size)


def unpatchify(x: torch.Tensor, grid: tuple[int, int], patch_size: int) -> torch.Tensor:
    """Inverse of :func:`patchify`.

    Shapes:
        x ``[..., h*w, p*p*C]`` -> ``[..., C, h*p, w*p]``.
    """
    h, w = grid
    num_tokens, dim = x.shape[-2:]
    if num_tokens != h * w or dim % (patch_size * patch_size):
        raise ValueError(
            f"unpatchify: patches {tuple(x.shape[-2:])} do not fit grid {tuple(grid)} with patch_size={patch_size}"
        )
    return rearrange(x, "... (h w) (p1 p2 c) -> ... c (h p1) (w p2)", h=h, w=w, p1=patch_size, p2=patch_size)


def depth_to_patches(
    depth: torch.Tensor, scale: torch.Tensor, patch_size: int, *, min_depth: float = 1e-6
) -> torch.Tensor:
    """``log(depth / scale)`` cut into patches (the DD signal and its conditioning).

    Args:
        depth: positive z-depth (a 3DFM prediction is dense; values below ``min_depth`` are
            clamped, a guard for the logarithm).
        scale: one positive reference depth per sample (source 0's median depth).
        patch_size: patch side.
        min_depth: clamp of ``depth`` before the logarithm.

    Shapes:
        depth ``[B, S, H, W]``, scale ``[B]`` -> ``[B, S, P, p*p]``.
    """
    check_shapes(depth=(depth, "B S H W"), scale=(scale, "B"))
    if not bool((scale > 0).all()):
        raise ValueError("scale: the reference depth must be positive")
    log_ratio = torch.log(depth.float().clamp_min(min_depth)) - torch.log(scale.float())[:, None, None, None]
    return patchify(log_ratio[:, :, None], patch_size)  # [B, S, P, p*p]


def patches_to_depth(
    patches: torch.Tensor, scale: torch.Tensor, *, grid: tuple[int, int], patch_size: int
) -> torch.Tensor:
    """Inverse of :func:`depth_to_patches`: ``scale · exp(unpatchify(patches))``.

    Shapes:
        patches ``[B, S, P, p*p]``, scale ``[B]`` -> depth ``[B, S, H, W]``.
    """
    check_shapes(patches=(patches, f"B S P {patch_size * patch_size}"), scale=(scale, "B"))
    log_ratio = unpatchify(patches.float(), grid, patch_size)[:, :, 0]  # [B, S, H, W]
    return scale.float()[:, None, None, None] * torch.exp(log_ratio)


# -- the shared flow-matching objective ------------------------------------------------------
# -- config ----------------------------------------------------------------------------------
def dd_dit_config(
    *,
    width: int,
    depth: int,
    num_heads: int,
    patch_size: int = 14,
    condition: DDCondition = "depth",
    camera_conditioning: CameraConditioning = "pose12",
) -> DiTConfig:
    """The DD denoiser: Z3D's DiT with ``patch_size²``-channel signal and taps.

    ``camera_conditioning``: ``"pose12"`` (the paper's DD: the 12-d pose through adaLN),
    ``"rays"``, ``"rays_prior"`` or ``"rays_render"`` (:data:`DD_CAMERA_CONDITIONINGS`: Z3D's
    per-token rays, the reprojected source depth with its coverage, and the 3DFM's depth of the
    rendered target view, which need no 3DFM token).
    """
    if condition not in _NUM_TAPS:
        raise ValueError(f"condition: unknown {condition!r}; known {sorted(_NUM_TAPS)}")
    dim = patch_size * patch_size
    return DiTConfig(
        width=width,
        depth=depth,
        num_heads=num_heads,
        token_dim=dim,
        tap_dim=dim,
        num_taps=_NUM_TAPS[condition],
        camera_conditioning=camera_conditioning,
    )


@dataclass(frozen=True, kw_only=True)
class DepthDiffusionConfig:
    """The Depth Diffusion baseline (the backbone's config travels with its own weights).

    Attributes:
        backbone_arch: registry name of the 3DFM family whose depth is diffused.
        patch_size: side of the depth patches; must equal the backbone's patch size.
        condition: ``"depth"``: one tap, the source log-depth ratio; ``"depth_conf"``: plus
            a second tap with the log of the 3DFM's depth confidence.
        dit: the denoiser (``token_dim = tap_dim = patch_size²``; ``dd_dit_config``).
        flow: flow-matching training and sampling settings (Z3D's).
        min_depth: clamp before the logarithm.
    """

    backbone_arch: str = "vggt"
    patch_size: int = 14
    condition: DDCondition = "depth"
    dit: DiTConfig
    flow: FlowMatchingConfig = field(default_factory=FlowMatchingConfig)
    min_depth: float = 1e-6

    def __post_init__(self) -> None:
        if self.condition not in _NUM_TAPS:
            raise ValueError(f"DepthDiffusionConfig.condition: unknown {self.condition!r}")
        dim = self.patch_size * self.patch_size
        if self.dit.in_dim != dim or self.dit.source_dim != dim:
            raise ValueError(
                f"DepthDiffusionConfig.dit: token_dim {self.dit.in_dim} and tap_dim {self.dit.source_dim} "
                f"must equal patch_size² = {dim}"
            )
        if self.dit.num_taps != _NUM_TAPS[self.condition]:
            raise ValueError(
                f"DepthDiffusionConfig.dit.num_taps {self.dit.num_taps} != {_NUM_TAPS[self.condition]} "
                f"taps of condition={self.condition!r}"
            )
        if not self.min_depth > 0:
            raise ValueError(f"DepthDiffusionConfig.min_depth must be > 0, got {self.min_depth}")
        if self.dit.camera_conditioning not in DD_CAMERA_CONDITIONINGS:
            raise ValueError(
                f"DepthDiffusionConfig.dit.camera_conditioning: {self.dit.camera_conditioning!r} is not one "
                f"of DD's {DD_CAMERA_CONDITIONINGS} ('rays_warp' hands over a 3DFM token, which DD never sees)"
            )


@dataclass(frozen=True)
class DepthCondition:
    """What conditions the DD denoiser: the patchified 3DFM source depth.

    Attributes:
        taps: ``num_taps`` tensors ``[B, S_src, P, p*p]`` (log-depth ratio, then log-confidence).
        grid: the patch grid ``(h, w)``.
        median: source 0's median predicted depth ``[B]`` (the 3DFM's units).
        depth: the 3DFM source depth ``[B, S_src, H, W]``.
    """

    taps: tuple[torch.Tensor, ...]
    grid: tuple[int, int]
    median: torch.Tensor
    depth: torch.Tensor


@dataclass(frozen=True)
class DepthDiffusionPrediction:
    """Target depth sampled by DD.

    Attributes:
        depth: ``[B, S_tgt, H, W]`` z-depth in the units of ``scale``.
        log_ratio: the sampled signal ``log(depth / scale)`` as patches ``[B, S_tgt, P, p*p]``.
        scale: source 0's median depth used for the poses and the output units ``[B]``.
    """

    depth: torch.Tensor
    log_ratio: torch.Tensor
    scale: torch.Tensor


# -- the model -------------------------------------------------------------------------------
class DepthDiffusionModel(FrozenEncoderFlowModel):
    """Frozen 3DFM (depth only) + Z3D's DiT over depth patches + per-channel statistics.

    Args:
        config: the model configuration.
        backbone: a frozen 3DFM implementing :class:`TokenBackbone`; only its depth is used.
    """

    config: DepthDiffusionConfig

    def __init__(self, config: DepthDiffusionConfig, backbone: nn.Module) -> None:
        if not isinstance(backbone, TokenBackbone):
            raise TypeError(
                f"DepthDiffusionModel: {type(backbone).__name__} does not implement TokenBackbone"
            )
        if backbone.patch_size != config.patch_size:
            raise ValueError(
                f"DepthDiffusionConfig.patch_size {config.patch_size} != backbone patch size {backbone.patch_size}"
            )
        super().__init__(config, backbone, token_dim=config.dit.in_dim)

    # -- depth from the 3DFM -------------------------------------------------------------
    def condition_from_depth(self, depth: torch.Tensor, conf: torch.Tensor | None = None) -> DepthCondition:
        """The conditioning taps of a dense source depth (the 3DFM's; any other dense map works).

        Every pixel must be positive: a depth with holes (GT) needs them filled first, since
        holes would be clamped to ``min_depth`` and dominate the log-ratios.

        Shapes:
            depth ``[B, S_src, H, W]``, conf ``[B, S_src, H, W]`` -> taps ``[B, S_src, P, p*p]``.
        """
        check_shapes(depth=(depth, "B S H W"), conf=(conf, "B S H W"))
        p = self.config.patch_size
        median = source_depth_scale(depth, depth > 0)  # [B]
        taps = [depth_to_patches(depth, median, p, min_depth=self.config.min_depth)]
        if self.config.condition == "depth_conf":
            if conf is None:
                raise ValueError("conf: condition='depth_conf' needs the 3DFM's depth confidence")
            ones = torch.ones_like(median)
            taps.append(depth_to_patches(conf, ones, p, min_depth=self.config.min_depth))  # log conf
        H, W = depth.shape[-2:]
        return DepthCondition(taps=tuple(taps), grid=(H // p, W // p), median=median, depth=depth)

    @torch.no_grad()
    def encode_sources(self, src_images: torch.Tensor) -> DepthCondition:
        """3DFM depth of the sources encoded alone, as conditioning taps.

        Shapes:
            src_images ``[B, S_src, 3, H, W]`` -> taps ``[B, S_src, P, p*p]``.
        """
        tokens = self.backbone.encode(src_images)
        pred = self.backbone.decode_depth(tokens.patch_taps(), grid=tokens.grid)
        return self.condition_from_depth(pred.depth.float(), pred.conf.float())

    @torch.no_grad()
    def encode_targets(self, src_images: torch.Tensor, tgt_images: torch.Tensor) -> torch.Tensor:
        """The clean signal: 3DFM target depth (encoded after the sources) as log-ratio patches.

        The reference depth is source 0's median *in the same joint run*, so the ratio does
        not depend on the scale the 3DFM picks for that run.

        Shapes:
            src_images ``[B, S_src, 3, H, W]``, tgt_images ``[B, S_tgt, 3, H, W]`` -> ``[B, S_tgt, P, p*p]``.
        """
        check_shapes(src=(src_images, "B S_src 3 H W"), tgt=(tgt_images, "B S_tgt 3 H W"))
        num_src = src_images.shape[1]
        tokens = self.backbone.encode(torch.cat([src_images, tgt_images], dim=1))
        depth = self.backbone.decode_depth(tokens.patch_taps(), grid=tokens.grid).depth.float()
        median = source_depth_scale(depth[:, :num_src], depth[:, :num_src] > 0)  # [B]
        return depth_to_patches(
            depth[:, num_src:], median, self.config.patch_size, min_depth=self.config.min_depth
        )

    @torch.no_grad()
    def render_targets(
        self, src_images: torch.Tensor, source_depth: torch.Tensor, **cameras: torch.Tensor
    ) -> torch.Tensor:
        """The 3DFM's depth of every target view rendered from the sources, as ``x0`` is made.

        The sources' pixels are forward-warped into the targets by ``source_depth`` (rescaled
        so that source 0's median is 1, translations divided by ``pose_scale``:
        :func:`z3d.model.render_target_views`, whose keywords ``cameras`` are), and the
        renderings are encoded after the sources in place of the target images
        (:meth:`encode_targets`).

        Shapes:
            src_images [B, S_src, 3, H, W], source_depth [B, S_src, H, W] (any units), K_src
            [B, S_src, 3, 3], cam_from_world_src [B, S_src, 4, 4], K_tgt [B, S_tgt, 3, 3],
            cam_from_world_tgt [B, S_tgt, 4, 4], pose_scale [B] -> [B, S_tgt, P, p*p].
        """
        rendered = render_target_views(src_images, source_depth, **cameras)  # [B, S_tgt, 3, H, W]
        return self.encode_targets(src_images, rendered.to(src_images.device, src_images.dtype))

    def camera_geometry(
        self,
        *,
        cam_from_world_src: torch.Tensor,
        K_src: torch.Tensor,
        cam_from_world_tgt: torch.Tensor,
        K_tgt: torch.Tensor,
        pose_scale: torch.Tensor,
        grid: tuple[int, int],
        source_taps: Sequence[torch.Tensor],
        render_patches: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Per-token camera features of the targets and sources (``(None, None)`` for ``"pose12"``).

        As Z3D's (:func:`z3d.model.ray_conditioning`, computed on the CPU); the prior's source
        depth is read back from the first tap (``exp`` of the log-ratio: the depth over source
        0's median). ``"rays_render"`` adds ``render_patches`` (:meth:`render_targets`),
        standardised as ``x0``, and their coverage (:func:`z3d.model.with_rendered_view`). The
        features are returned on the taps' device.

        Shapes:
            cam_from_world_src [B, S_src, 4, 4], K_src [B, S_src, 3, 3], cam_from_world_tgt
            [B, S_tgt, 4, 4], K_tgt [B, S_tgt, 3, 3], pose_scale [B], source_taps L x
            [B, S_src, P, p*p], render_patches [B, S_tgt, P, p*p] -> [B, S_tgt, P, G_tgt],
            [B, S_src, P, 6].
        """
        dit = self.config.dit
        if dit.camera_conditioning == "pose12":
            return None, None
        depth = torch.exp(unpatchify(source_taps[0].float(), grid, self.config.patch_size)[:, :, 0])
        target, src_rays, depth_tgt = ray_conditioning(
            dit, patch_size=self.config.patch_size, cam_from_world_src=cam_from_world_src.cpu(),
            K_src=K_src.cpu(), cam_from_world_tgt=cam_from_world_tgt.cpu(), K_tgt=K_tgt.cpu(),
            pose_scale=pose_scale.cpu(), grid=grid, source_depth=depth.cpu(),
        )  # fmt: skip
        if dit.camera_conditioning == "rays_render":
            if render_patches is None:
                raise ValueError(
                    "render_patches: camera_conditioning='rays_render' needs the rendered views' depth"
                )
            target = with_rendered_view(
                target, self.standardized_on_cpu(render_patches), depth_tgt, grid=grid,
                patch_size=self.config.patch_size,
            )  # fmt: skip
        device = source_taps[0].device
        return target.to(device), src_rays.to(device)

    def decode(self, patches: torch.Tensor, *, grid: tuple[int, int], scale: torch.Tensor) -> torch.Tensor:
        """Depth ``[B, S_tgt, H, W]`` in the units of ``scale`` [B] (source 0's median depth)."""
        return patches_to_depth(patches, scale, grid=grid, patch_size=self.config.patch_size)

    @torch.no_grad()
    def predict(
        self,
        src_images: torch.Tensor,
        cam_from_world_src0: torch.Tensor,
        cam_from_world_tgt: torch.Tensor,
        *,
        scale: torch.Tensor | None = None,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
        solver: Solver = "euler",
        cam_from_world_src: torch.Tensor | None = None,
        K_src: torch.Tensor | None = None,
        K_tgt: torch.Tensor | None = None,
    ) -> DepthDiffusionPrediction:
        """Target depth from source images and target poses.

        Args:
            src_images: source RGB in [0, 1], source 0 first.
            cam_from_world_src0: source 0's pose (OpenCV world -> camera).
            cam_from_world_tgt: the target poses, same world frame and units.
            scale: source 0's median depth in the poses' units (DECISIONS §5: a metric scale
                or depth the user has); ``None`` takes the 3DFM's own, and the poses are
                then assumed to be in the 3DFM's units.
            num_steps: solver steps (default ``flow.num_inference_steps``).
            generator: RNG of the starting noise.
            solver: the ODE solver (:data:`z3d.diffusion.sampling.SOLVERS`).
            cam_from_world_src, K_src, K_tgt: every source's pose (source 0 first, the same
                as ``cam_from_world_src0``) and the intrinsics of sources and targets in
                pixels of ``src_images``; needed by a ray camera conditioning only.

        Returns:
            Depth in the units of ``scale``.

        Shapes:
            src_images ``[B, S_src, 3, H, W]``, cam_from_world_src0 ``[B, 4, 4]``,
            cam_from_world_tgt ``[B, S_tgt, 4, 4]``, cam_from_world_src ``[B, S_src, 4, 4]``,
            K_src ``[B, S_src, 3, 3]``, K_tgt ``[B, S_tgt, 3, 3]`` -> depth ``[B, S_tgt, H, W]``.
        """
        check_shapes(
            src_images=(src_images, "B S 3 H W"),
            cam_from_world_src0=(cam_from_world_src0, "B 4 4"),
            cam_from_world_tgt=(cam_from_world_tgt, "B S_tgt 4 4"),
            scale=(scale, "B"),
            cam_from_world_src=(cam_from_world_src, "B S 4 4"),
            K_src=(K_src, "B S 3 3"),
            K_tgt=(K_tgt, "B S_tgt 3 3"),
        )
        conditioning = self.config.dit.camera_conditioning
        if conditioning != "pose12" and (cam_from_world_src is None or K_src is None or K_tgt is None):
            raise ValueError(
                f"DepthDiffusionModel.predict: camera_conditioning={conditioning!r} needs "
                "cam_from_world_src, K_src and K_tgt"
            )
        condition = self.encode_sources(src_images)
        scale = condition.median if scale is None else scale.float()
        pose12 = relative_pose12(cam_from_world_src0, cam_from_world_tgt, scale)
        render_patches = None
        if conditioning == "rays_render":
            render_patches = self.render_targets(
                src_images, condition.depth, K_src=K_src, cam_from_world_src=cam_from_world_src,
                K_tgt=K_tgt, cam_from_world_tgt=cam_from_world_tgt, pose_scale=scale,
            )  # fmt: skip
        tgt_geo, src_geo = self.camera_geometry(
            cam_from_world_src=cam_from_world_src, K_src=K_src, cam_from_world_tgt=cam_from_world_tgt,
            K_tgt=K_tgt, pose_scale=scale, grid=condition.grid, source_taps=condition.taps,
            render_patches=render_patches,
        )  # fmt: skip  # (None, None) for pose12
        patches = self.sample(
            condition.taps, pose12, grid=condition.grid, num_steps=num_steps, generator=generator,
            solver=solver, target_geometry=tgt_geo, source_geometry=src_geo,
        )  # fmt: skip
        depth = self.decode(patches, grid=condition.grid, scale=scale)
        return DepthDiffusionPrediction(depth=depth, log_ratio=patches, scale=scale)


# -- checkpoints -----------------------------------------------------------------------------


def save_model_dir(
    directory: str | Path,
    *,
    arch: str,
    config: Any,
    state_dict: Mapping[str, torch.Tensor],
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``config.json`` (arch, config class, config, ``extra``) + ``model.safetensors`` atomically."""
    from safetensors.torch import save_file

    state = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    directory = Path(directory)
    with atomic_dir(directory) as tmp:
        save_file(state, str(tmp / WEIGHTS_NAME), metadata={"arch": arch, "format": "z3d"})
        payload = {
            "arch": arch,
            "class": type(config).__name__,
            "config": config_to_dict(config),
            **(extra or {}),
        }
        (tmp / CONFIG_NAME).write_text(json.dumps(payload, indent=2) + "\n")
    return directory


def read_model_dir(
    directory: str | Path, *, arch: str, config_cls: type[ConfigT]
) -> tuple[ConfigT, dict[str, torch.Tensor], dict[str, Any]]:
    """Read a directory written by :func:`save_model_dir`: ``(config, state_dict, payload)``.

    Raises:
        FileNotFoundError: a file is missing.
        ValueError: the directory holds another architecture or a malformed config.
    """
    from z3d.backbones.checkpoint import read_state_dict

    directory = Path(directory)
    path = directory / CONFIG_NAME
    payload = read_json_object(path)
    if payload.get("arch") != arch or "config" not in payload:
        raise ValueError(
            f"{path}: field 'arch' is {payload.get('arch')!r}, expected {arch!r} (with a 'config')"
        )
    config = config_from_dict(config_cls, payload["config"], where=f"{path}:config")
    return config, read_state_dict(directory / WEIGHTS_NAME), payload


def _trainable_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """Every tensor but the frozen backbone's (which travels with its own checkpoint)."""
    return {k: v for k, v in model.state_dict().items() if not k.startswith("backbone.")}


def save_depth_diffusion(
    model: DepthDiffusionModel, directory: str | Path, *, backbone_dir: str | None = None
) -> Path:
    """Save the denoiser and statistics (not the backbone); ``backbone_dir`` is recorded."""
    return save_model_dir(
        directory,
        arch="depth_diffusion",
        config=model.config,
        state_dict=_trainable_state(model),
        extra={"backbone": backbone_dir},
    )


def load_depth_diffusion(
    directory: str | Path, *, backbone: nn.Module | None = None, device: torch.device | str = "cpu"
) -> DepthDiffusionModel:
    """Load a DD model strictly; the backbone is ``backbone`` or the one recorded at save time."""
    from z3d.backbones.checkpoint import load_backbone, load_state_dict_into

    config, state, payload = read_model_dir(
        directory, arch="depth_diffusion", config_cls=DepthDiffusionConfig
    )
    if backbone is None:
        if not payload.get("backbone"):
            raise ValueError(f"{Path(directory) / CONFIG_NAME}: no 'backbone' recorded; pass backbone=")
        backbone = load_backbone(payload["backbone"])
    model = DepthDiffusionModel(config, backbone)
    target = nn.ModuleDict({"denoiser": model.denoiser, "standardizer": model.standardizer})
    load_state_dict_into(target, state, source=str(Path(directory) / WEIGHTS_NAME))
    return model.to(device).eval()
