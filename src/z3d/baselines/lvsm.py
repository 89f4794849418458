"""LVSM + 3DFM baseline (paper §4 "Baselines", DECISIONS §12).

LVSM (Jin et al., ICLR 2025) synthesises a target image from posed input images with
minimal 3D inductive bias; the 3DFM then predicts depth on the synthesised image. This is
z3d's own implementation of LVSM's *decoder-only* variant, written from the paper's
description:

1. Every pixel gets its Plücker ray ``(d, o × d)``: unit world direction ``d`` and moment
   ``o × d`` (``o`` the camera centre). The "world" is source 0's camera frame with
   translations divided by source 0's median depth (the scale rule of Z3D's poses,
   DECISIONS §5), so any global frame and any unit give the same tokens.
2. Input views: each ``p x p`` patch of ``[RGB ‖ Plücker]`` (``9·p²`` numbers) is linearly
   embedded. Target view: each patch of its Plücker rays alone (``6·p²``).
3. One plain pre-norm transformer (:class:`z3d.layers.block.Block`, QK-norm) runs full
   self-attention over ``[input tokens ; target tokens]``; each target view is decoded in
   its own sequence, so targets never see each other.
4. The target tokens go through LayerNorm, a linear map to ``3·p²`` and a sigmoid: RGB
   patches in [0, 1], un-patchified into the target image.

Trained with pixel MSE (plus, optionally, an L1 loss on image gradients; no perceptual
network). :class:`LVSMPlus3DFM` then feeds the sources and the synthesised targets to the
frozen 3DFM jointly, source 0 first, and returns the target depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from z3d.backbones.base import TokenBackbone
from z3d.baselines.depth_diffusion import patchify, read_model_dir, save_model_dir, unpatchify
from z3d.geometry.cameras import invert_rigid, relative_pose
from z3d.geometry.projection import camera_rays
from z3d.layers.block import Block
from z3d.model import source_depth_scale
from z3d.utils.shapes import check_shapes

__all__ = [
    "LVSM",
    "LVSMConfig",
    "LVSMDepthPrediction",
    "LVSMLossConfig",
    "LVSMPlus3DFM",
    "load_lvsm",
    "lvsm_loss",
    "plucker_rays",
    "rays_in_reference_frame",
    "save_lvsm",
]


@dataclass(frozen=True, kw_only=True)
class LVSMConfig:
    """The decoder-only view synthesiser.

    Attributes:
        patch_size: side of the image patches (LVSM: 8).
        width: transformer width ``D``.
        depth: number of transformer blocks.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width / ``width``.
        qk_norm: per-head LayerNorm on queries and keys (LVSM uses it for stability).
        norm_eps: epsilon of the layer norms.
    """

    patch_size: int = 8
    width: int = 256
    depth: int = 8
    num_heads: int = 4
    mlp_ratio: float = 4.0
    qk_norm: bool = True
    norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("patch_size", "width", "depth", "num_heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"LVSMConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.num_heads:
            raise ValueError(f"LVSMConfig.width={self.width} is not divisible by num_heads={self.num_heads}")


@dataclass(frozen=True, kw_only=True)
class LVSMLossConfig:
    """Weights of the synthesis loss.

    Attributes:
        mse_weight: pixel MSE.
        gradient_weight: L1 between the horizontal / vertical finite differences of the
            rendered and the true image (sharpens edges; no perceptual network).
    """

    mse_weight: float = 1.0
    gradient_weight: float = 0.0

    def __post_init__(self) -> None:
        if self.mse_weight < 0 or self.gradient_weight < 0:
            raise ValueError("LVSMLossConfig: weights must be >= 0")


# -- rays ------------------------------------------------------------------------------------
def plucker_rays(K: torch.Tensor, world_from_cam: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Plücker coordinates ``(d, o × d)`` of the ray through every pixel centre.

    Args:
        K: intrinsics in pixels (OpenCV, integer pixel centres).
        world_from_cam: camera-to-world rigid transforms (OpenCV camera frame).
        H: image height.
        W: image width.

    Returns:
        Unit world direction ``d`` (channels 0–2) and moment ``o × d`` (channels 3–5).

    Shapes:
        K ``[..., 3, 3]``, world_from_cam ``[..., 4, 4]`` -> ``[..., H, W, 6]``.
    """
    origins, directions = camera_rays(K, world_from_cam, H, W)  # [..., H, W, 3] each
    directions = directions / directions.norm(dim=-1, keepdim=True)  # z = 1 in camera -> unit
    moments = torch.cross(origins, directions, dim=-1)
    return torch.cat([directions, moments], dim=-1)  # [..., H, W, 6]


def rays_in_reference_frame(
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    cam_from_world_ref: torch.Tensor,
    scale: torch.Tensor,
    *,
    image_size: tuple[int, int],
) -> torch.Tensor:
    """Plücker rays of every view in the reference (source 0) camera frame, translations / ``scale``.

    Shapes:
        K ``[B, S, 3, 3]``, cam_from_world ``[B, S, 4, 4]``, cam_from_world_ref ``[B, 4, 4]``,
        scale ``[B]`` -> channels-first rays ``[B, S, 6, H, W]``.
    """
    check_shapes(
        K=(K, "B S 3 3"),
        cam_from_world=(cam_from_world, "B S 4 4"),
        cam_from_world_ref=(cam_from_world_ref, "B 4 4"),
        scale=(scale, "B"),
    )
    if not bool((scale > 0).all()):
        raise ValueError("scale: the reference depth must be positive")
    view_from_ref = relative_pose(
        cam_from_world.double(), cam_from_world_ref[:, None].double()
    )  # [B, S, 4, 4]
    ref_from_view = invert_rigid(view_from_ref)
    ref_from_view[..., :3, 3] /= scale.double()[:, None, None]
    # Poses are composed in float64; the per-pixel rays of the normalised cameras need only
    # float32, but never bf16: geometry stays out of the training autocast.
    with torch.autocast(K.device.type, enabled=False):
        rays = plucker_rays(K.float(), ref_from_view.float(), *image_size)  # [B, S, H, W, 6]
    return rays.permute(0, 1, 4, 2, 3).float()  # [B, S, 6, H, W]


# -- the synthesiser -------------------------------------------------------------------------
class LVSM(nn.Module):
    """Decoder-only LVSM: input ``[RGB ‖ Plücker]`` tokens + target Plücker tokens -> target RGB.

    Args:
        config: the architecture.
    """

    def __init__(self, config: LVSMConfig) -> None:
        super().__init__()
        self.config = config
        p, D = config.patch_size, config.width
        self.input_embed = nn.Linear(9 * p * p, D)
        self.target_embed = nn.Linear(6 * p * p, D)
        self.norm_in = nn.LayerNorm(D, eps=config.norm_eps)
        self.blocks = nn.ModuleList(
            Block(
                D,
                config.num_heads,
                mlp_ratio=config.mlp_ratio,
                norm_eps=config.norm_eps,
                qk_norm=config.qk_norm,
            )
            for _ in range(config.depth)
        )
        self.norm_out = nn.LayerNorm(D, eps=config.norm_eps)
        self.head = nn.Linear(D, 3 * p * p)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """N(0, 0.02) linears, zero biases; residual outputs scaled by ``1/sqrt(2·depth)`` (GPT-2)."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        residual_std = 0.02 / (2 * self.config.depth) ** 0.5
        for block in self.blocks:
            nn.init.trunc_normal_(block.attn.proj.weight, std=residual_std)
            nn.init.trunc_normal_(block.mlp.fc2.weight, std=residual_std)

    def forward(
        self,
        src_images: torch.Tensor,
        *,
        src_K: torch.Tensor,
        src_cam_from_world: torch.Tensor,
        tgt_K: torch.Tensor,
        tgt_cam_from_world: torch.Tensor,
        scale: torch.Tensor,
    ) -> torch.Tensor:
        """Render every target view.

        Args:
            src_images: posed input RGB in [0, 1], source 0 first (it sets the frame).
            src_K: input intrinsics in pixels.
            src_cam_from_world: input poses (OpenCV world -> camera).
            tgt_K: target intrinsics in pixels.
            tgt_cam_from_world: target poses, same world frame.
            scale: source 0's median depth in the poses' units (divides all translations).

        Returns:
            Target RGB in [0, 1].

        Shapes:
            src_images ``[B, S_src, 3, H, W]``, src_K ``[B, S_src, 3, 3]``, src_cam_from_world
            ``[B, S_src, 4, 4]``, tgt_K ``[B, S_tgt, 3, 3]``, tgt_cam_from_world ``[B, S_tgt, 4, 4]``,
            scale ``[B]`` -> ``[B, S_tgt, 3, H, W]``.
        """
        check_shapes(
            src_images=(src_images, "B S_src 3 H W"),
            src_K=(src_K, "B S_src 3 3"),
            src_cam_from_world=(src_cam_from_world, "B S_src 4 4"),
            tgt_K=(tgt_K, "B S_tgt 3 3"),
            tgt_cam_from_world=(tgt_cam_from_world, "B S_tgt 4 4"),
            scale=(scale, "B"),
        )
        B, S_src, _, H, W = src_images.shape
        S_tgt = tgt_K.shape[1]
        p = self.config.patch_size
        ref = src_cam_from_world[:, 0]
        src_rays = rays_in_reference_frame(src_K, src_cam_from_world, ref, scale, image_size=(H, W))
        tgt_rays = rays_in_reference_frame(tgt_K, tgt_cam_from_world, ref, scale, image_size=(H, W))
        src_in = torch.cat([2.0 * src_images.float() - 1.0, src_rays], dim=2)  # [B, S_src, 9, H, W]
        src_tokens = self.input_embed(patchify(src_in, p)).flatten(1, 2)  # [B, S_src*P, D]
        tgt_tokens = self.target_embed(patchify(tgt_rays, p))  # [B, S_tgt, P, D]
        num_patches = tgt_tokens.shape[2]
        # Each target view is decoded in its own sequence [inputs ; target].
        src_tokens = src_tokens[:, None].expand(B, S_tgt, *src_tokens.shape[1:])  # [B, S_tgt, S_src*P, D]
        x = torch.cat([src_tokens, tgt_tokens], dim=2).flatten(0, 1)  # [B*S_tgt, (S_src+1)*P, D]
        x = self.norm_in(x)
        for block in self.blocks:
            x = block(x)
        x = self.norm_out(x[:, -num_patches:])  # [B*S_tgt, P, D]
        rgb = torch.sigmoid(self.head(x).float()).reshape(
            B, S_tgt, num_patches, 3 * p * p
        )  # [B, S_tgt, P, 3p²]
        return unpatchify(rgb, (H // p, W // p), p)  # [B, S_tgt, 3, H, W]


def save_lvsm(model: LVSM, directory: str | Path) -> Path:
    """Write ``config.json`` + ``model.safetensors`` of a view synthesiser, atomically."""
    return save_model_dir(directory, arch="lvsm", config=model.config, state_dict=model.state_dict())


def load_lvsm(directory: str | Path, *, device: torch.device | str = "cpu") -> LVSM:
    """Build and strictly load a view synthesiser saved by :func:`save_lvsm`."""
    from z3d.backbones.checkpoint import load_state_dict_into

    config, state, _ = read_model_dir(directory, arch="lvsm", config_cls=LVSMConfig)
    model = LVSM(config)
    load_state_dict_into(model, state, source=str(Path(directory) / "model.safetensors"))
    return model.to(device).eval()


def lvsm_loss(
    pred: torch.Tensor, target: torch.Tensor, config: LVSMLossConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Synthesis loss: weighted pixel MSE + L1 on image gradients; details include PSNR.

    Shapes:
        pred, target ``[B, S, 3, H, W]`` in [0, 1].
    """
    check_shapes(pred=(pred, "B S 3 H W"), target=(target, "B S 3 H W"))
    pred, target = pred.float(), target.float()
    mse = torch.mean((pred - target) ** 2)
    dx = (pred.diff(dim=-1) - target.diff(dim=-1)).abs().mean()
    dy = (pred.diff(dim=-2) - target.diff(dim=-2)).abs().mean()
    grad = 0.5 * (dx + dy)
    total = config.mse_weight * mse + config.gradient_weight * grad
    psnr = -10.0 * torch.log10(mse.detach().clamp_min(1e-10))
    return total, {"mse": mse.detach(), "grad_l1": grad.detach(), "psnr": psnr}


# -- LVSM followed by the 3DFM ---------------------------------------------------------------
@dataclass(frozen=True)
class LVSMDepthPrediction:
    """Output of :class:`LVSMPlus3DFM`.

    Attributes:
        images: synthesised target RGB ``[B, S_tgt, 3, H, W]``.
        depth: the 3DFM's depth of the synthesised targets ``[B, S_tgt, H, W]``, in the units of ``scale``.
        conf: the 3DFM's depth confidence ``[B, S_tgt, H, W]``.
        scale: source 0's median depth that set the poses' and the depth's units ``[B]``.
    """

    images: torch.Tensor
    depth: torch.Tensor
    conf: torch.Tensor
    scale: torch.Tensor


class LVSMPlus3DFM(nn.Module):
    """LVSM renders the targets; the frozen 3DFM predicts their depth alongside the sources.

    The 3DFM sees ``[sources ; synthesised targets]`` in one sequence, source 0 first (the
    arrangement Z3D's target tokens come from), and its target depth is brought to the units
    of ``scale`` by the ratio of ``scale`` to its own median depth of source 0.

    Args:
        lvsm: a trained view synthesiser.
        backbone: a frozen 3DFM implementing :class:`TokenBackbone`.
    """

    def __init__(self, lvsm: LVSM, backbone: nn.Module) -> None:
        super().__init__()
        if not isinstance(backbone, TokenBackbone):
            raise TypeError(f"LVSMPlus3DFM: {type(backbone).__name__} does not implement TokenBackbone")
        self.lvsm = lvsm
        self.backbone = backbone.eval().requires_grad_(False)

    @torch.no_grad()
    def _depth(self, images: torch.Tensor):
        tokens = self.backbone.encode(images)
        return self.backbone.decode_depth(tokens.patch_taps(), grid=tokens.grid)

    @torch.no_grad()
    def forward(
        self,
        src_images: torch.Tensor,
        *,
        src_K: torch.Tensor,
        src_cam_from_world: torch.Tensor,
        tgt_K: torch.Tensor,
        tgt_cam_from_world: torch.Tensor,
        scale: torch.Tensor | None = None,
    ) -> LVSMDepthPrediction:
        """Synthesise the targets, then predict their depth.

        Args:
            src_images: source RGB in [0, 1], source 0 first.
            src_K, src_cam_from_world: source intrinsics (pixels) and poses (OpenCV).
            tgt_K, tgt_cam_from_world: target intrinsics and poses, same world frame.
            scale: source 0's median depth in the poses' units (DECISIONS §5); ``None``
                takes the 3DFM's own on the sources alone (poses assumed in those units).

        Returns:
            The synthesised images and their depth in the units of ``scale``.

        Shapes:
            as :meth:`LVSM.forward`; depth, conf ``[B, S_tgt, H, W]``.
        """
        num_src = src_images.shape[1]
        if scale is None:
            alone = self._depth(src_images).depth.float()
            scale = source_depth_scale(alone, alone > 0)
        scale = scale.float()
        images = self.lvsm(
            src_images,
            src_K=src_K,
            src_cam_from_world=src_cam_from_world,
            tgt_K=tgt_K,
            tgt_cam_from_world=tgt_cam_from_world,
            scale=scale,
        )
        pred = self._depth(torch.cat([src_images.float(), images], dim=1))
        depth = pred.depth.float()
        joint_median = source_depth_scale(depth[:, :num_src], depth[:, :num_src] > 0)  # [B]
        factor = (scale / joint_median)[:, None, None, None]
        return LVSMDepthPrediction(
            images=images, depth=depth[:, num_src:] * factor, conf=pred.conf[:, num_src:].float(), scale=scale
        )
