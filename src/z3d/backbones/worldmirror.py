"""WorldMirror (HunyuanWorld-Mirror 1.0): VGGT's architecture plus multi-modal prior tokens.

Facts: shared/spec/VGGT.md §10. The backbone is VGGT's aggregator (DINOv2-reg patch embed,
alternating frame / global blocks with qk-norm and 2D RoPE) with two extra special tokens
per frame for the priors, so the layout is ``[camera, registers (4), pose, ray, patches]``
(``patch_start_idx`` 7). Absent priors give zero pose / ray tokens and no depth term. Only
the DPT taps (layers 4, 11, 17, 23) are returned, and the camera head reads the last one.

z3d reuses its VGGT modules; :func:`worldmirror_remap` renames the upstream keys
(``visual_geometry_transformer.*``, ``cam_head.*``, ``pts_head.*``, ``norm_head.*``) onto
them. The Gaussian-splatting branch (``gs_head.*``, ``gs_renderer.*``) is not built and is
dropped explicitly on load (:data:`WORLDMIRROR_DROP_PREFIXES`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import nn

from z3d.backbones.aggregator import Aggregator, AggregatorConfig, expand_special_tokens
from z3d.backbones.base import (
    BackboneTokens,
    DepthPrediction,
    TokenLayout,
    build_model,
    check_taps_and_heads,
    scaled_vggt_taps,
)
from z3d.backbones.image_encoder import DinoV2Config
from z3d.backbones.vggt import VGGTHeads
from z3d.heads.camera import CameraHead, CameraHeadConfig
from z3d.heads.dpt import DPTHead, DPTHeadConfig
from z3d.layers.mlp import Mlp
from z3d.utils.shapes import check_shapes

WORLDMIRROR_DROP_PREFIXES = ("gs_head.", "gs_renderer.")

# Upstream prefix -> z3d prefix, applied first match wins (more specific entries first).
_RENAMES: tuple[tuple[str, str], ...] = (
    ("visual_geometry_transformer.cam_token", "aggregator.camera_token"),
    ("visual_geometry_transformer.reg_token", "aggregator.register_token"),
    ("visual_geometry_transformer.", "aggregator."),
    ("cam_head.refine_net.", "camera_head.trunk."),
    ("cam_head.out_norm.", "camera_head.trunk_norm."),
    ("cam_head.init_token", "camera_head.empty_pose_tokens"),
    ("cam_head.param_embed.", "camera_head.embed_pose."),
    ("cam_head.adapt_norm_gen.", "camera_head.poseLN_modulation."),
    ("cam_head.param_predictor.", "camera_head.pose_branch."),
    ("cam_head.", "camera_head."),
    ("pts_head.", "point_head."),
    ("norm_head.", "normal_head."),
)


# -- priors ------------------------------------------------------------------------------
NUM_PRIOR_TOKENS = 2  # pose and ray tokens, after the registers
_POSE_MARGIN = 0.1  # normalised camera centres span [margin, 1 - margin] on the widest axis
_POSE_PERCENTILE_MIN_VIEWS = 10  # more views than this: robust 5-95 % range instead of min/max


@dataclass(frozen=True)
class WorldMirrorPriors:
    """Optional priors for WorldMirror's prompting; any field may be None.

    Attributes:
        world_from_cam: ``[B, S, 4, 4]`` camera-to-world (OpenCV), any world frame and scale.
        K: ``[B, S, 3, 3]`` intrinsics in pixels of the input images.
        depth: ``[B, S, h_d, w_d]`` z-depth at any resolution (0 or non-finite = invalid).
    """

    world_from_cam: torch.Tensor | None = None
    K: torch.Tensor | None = None
    depth: torch.Tensor | None = None

    def validate(self, *, B: int, S: int) -> None:
        """Check shapes against the image batch and that poses are rigid (ValueError naming the field)."""
        from z3d.geometry.cameras import validate_cam_from_world

        check_shapes(
            **{
                "priors.world_from_cam": (self.world_from_cam, f"{B} {S} 4 4"),
                "priors.K": (self.K, f"{B} {S} 3 3"),
                "priors.depth": (self.depth, f"{B} {S} h_d w_d"),
            }
        )
        if self.world_from_cam is not None:
            validate_cam_from_world(self.world_from_cam, field="priors.world_from_cam")
        if self.K is not None and not torch.isfinite(self.K).all():
            raise ValueError("priors.K: intrinsics must be finite")


def pose_prior(world_from_cam: torch.Tensor) -> torch.Tensor:
    """WorldMirror's 7-d pose prompt: camera centres normalised into the unit cube + quaternion.

    Per batch item the centres are centred on the middle of their range (5-95 % percentiles
    above 10 views, else min/max), divided by the widest range / 0.8, shifted to 0.5 and
    clamped to [0, 1], so the prompt is invariant to the world's origin and scale.

    Shapes:
        world_from_cam: B S 4 4 -> B S 7 (t_unit (3), quaternion xyzw of world_from_cam's R (4)).
    """
    from z3d.geometry.pose_encoding import mat_to_quat

    t = world_from_cam[..., :3, 3].float()  # [B, S, 3]
    if t.shape[1] > _POSE_PERCENTILE_MIN_VIEWS:
        lo = torch.quantile(t, 0.05, dim=1, keepdim=True)  # [B, 1, 3]
        hi = torch.quantile(t, 0.95, dim=1, keepdim=True)
    else:
        lo, hi = t.amin(dim=1, keepdim=True), t.amax(dim=1, keepdim=True)
    scale = (hi - lo).amax(dim=-1, keepdim=True) / (1 - 2 * _POSE_MARGIN)  # [B, 1, 1]
    t_unit = ((t - (lo + hi) / 2) / scale.clamp_min(1e-8) + 0.5).clamp(0.0, 1.0)  # one view -> 0.5
    quat = mat_to_quat(world_from_cam[..., :3, :3].float())  # [B, S, 4]
    return torch.cat([t_unit, quat], dim=-1)  # [B, S, 7]


def intrinsics_prior(K: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """WorldMirror's 4-d intrinsics prompt ``(fx/W, fy/H, cx/W, cy/H)``.

    Shapes:
        K: ... 3 3 -> ... 4
    """
    H, W = image_hw
    return torch.stack(
        [K[..., 0, 0] / W, K[..., 1, 1] / H, K[..., 0, 2] / W, K[..., 1, 2] / H], dim=-1
    ).float()


def normalize_depth_prior(depth: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Resize a depth prior to the images (bilinear) and map each frame to [0, 1].

    Each frame is normalised by the 1st and 99th percentiles of its positive values and
    clamped; invalid pixels (0 or non-finite) end at 0, and a frame without valid pixels is
    all zeros. The result is invariant to the depth's scale.

    Shapes:
        depth: B S h_d w_d -> B S H W
    """
    B, S = depth.shape[:2]
    d = depth.float()
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))
    if tuple(d.shape[-2:]) != tuple(image_hw):
        d = F.interpolate(
            d.reshape(B * S, 1, *d.shape[-2:]), size=image_hw, mode="bilinear", align_corners=False
        )
    d = d.reshape(B * S, *image_hw)  # [B*S, H, W]
    out = torch.zeros_like(d)
    for n in range(B * S):
        values = d[n][d[n] > 0]
        if values.numel() == 0:
            continue
        lo, hi = torch.quantile(values, torch.tensor([0.01, 0.99], device=d.device)).unbind(0)
        out[n] = ((d[n] - lo) / (hi - lo).clamp_min(1e-8)).clamp(0.0, 1.0)
    return out.reshape(B, S, *image_hw)


class _ChannelsToTokens(nn.Module):
    """``[N, C, h, w]`` -> ``[N, h*w, C]`` (row-major), a key-free step of ``depth_embed.proj``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(2).transpose(1, 2)  # [N, h*w, C]


class DepthPatchEmbed(nn.Module):
    """WorldMirror's "conv+mlp" depth embed: pixel-unshuffle by the patch size, then an MLP.

    Keys: ``proj.2.fc1`` / ``proj.2.fc2`` (``proj.0`` and ``proj.1`` hold no parameters).

    Args:
        patch_size: image patch size (14).
        hidden_features: MLP hidden width (4096 at full size).
        embed_dim: token width.
    """

    def __init__(self, patch_size: int, *, hidden_features: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Sequential(
            nn.PixelUnshuffle(patch_size), _ChannelsToTokens(), Mlp(patch_size**2, hidden_features, embed_dim)
        )

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """Normalised depth ``[N, 1, H, W]`` -> tokens ``[N, h*w, C]``."""
        return self.proj(depth)


def _rename(key: str) -> str:
    for old, new in _RENAMES:
        if key == old or (old.endswith(".") and key.startswith(old)):
            return new + key[len(old) :]
    return key


def worldmirror_remap(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename upstream WorldMirror keys to z3d's (keys already in z3d names pass through).

    Raises:
        ValueError: when two keys land on the same name.
    """
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        new = _rename(key)
        if new in out:
            raise ValueError(f"worldmirror_remap: both an upstream and a z3d key map to {new!r}")
        out[new] = value
    return out


class WorldMirrorAggregator(Aggregator):
    """VGGT's aggregator with WorldMirror's prior embedders and 7-token frame prefix.

    Args:
        config: the (VGGT) aggregator hyper-parameters; the prior MLPs use its width and
            ``mlp_ratio``, the depth patches its patch size.
    """

    def __init__(self, config: AggregatorConfig):
        super().__init__(config)
        C = config.embed_dim
        self.pose_embed = nn.Sequential(nn.Linear(7, C), nn.SiLU(), nn.Linear(C, C))
        self.ray_embed = nn.Sequential(nn.Linear(4, C), nn.SiLU(), nn.Linear(C, C))
        self.depth_embed = DepthPatchEmbed(
            config.image_encoder.patch_size, hidden_features=int(config.mlp_ratio * C), embed_dim=C
        )

    @property
    def patch_start_idx(self) -> int:
        """camera + registers + pose + ray tokens before the patches (7 at full size)."""
        return self.config.patch_start_idx + NUM_PRIOR_TOKENS

    def prior_tokens(
        self, priors: WorldMirrorPriors | None, B: int, S: int, H: int, W: int, *, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The pose and ray tokens ``[B*S, 1, C]`` and the depth term ``[B*S, h*w, C]`` (or None).

        A prior that is not given contributes zeros (pose / ray) or nothing (depth).
        """
        priors = priors or WorldMirrorPriors()
        zeros = like.new_zeros(B * S, 1, like.shape[-1])
        pose = ray = zeros
        if priors.world_from_cam is not None:
            pose = self.pose_embed(pose_prior(priors.world_from_cam).to(like.dtype)).reshape(B * S, 1, -1)
        if priors.K is not None:
            ray = self.ray_embed(intrinsics_prior(priors.K, (H, W)).to(like.dtype)).reshape(B * S, 1, -1)
        depth = None
        if priors.depth is not None:
            normed = normalize_depth_prior(priors.depth, (H, W)).to(like.dtype)  # [B, S, H, W]
            depth = self.depth_embed(normed.reshape(B * S, 1, H, W))  # [B*S, h*w, C]
        return pose, ray, depth

    def forward(
        self,
        images: torch.Tensor,
        *,
        priors: WorldMirrorPriors | None = None,
        layers: Sequence[int] | None = None,
    ) -> list[torch.Tensor]:
        """Aggregate a batch of image sequences, optionally with priors.

        Args:
            images: RGB in [0, 1]; H and W multiples of the patch size.
            priors: camera / intrinsics / depth priors (any subset, or None).
            layers: which layers to return (all when None); the others are not kept.

        Returns:
            One ``[B, S, 7 + h*w, 2C]`` tensor per requested layer, in order.

        Shapes:
            images: B S 3 H W
        """
        patches = self.embed_patches(images)  # [B*S, h*w, C]
        B, S, _, H, W = images.shape
        ps = self.config.image_encoder.patch_size
        h, w = H // ps, W // ps
        if priors is not None:
            priors.validate(B=B, S=S)
        pose, ray, depth = self.prior_tokens(priors, B, S, H, W, like=patches)
        if depth is not None:
            patches = patches + depth  # the depth prior is added to the image patch tokens
        camera = expand_special_tokens(self.camera_token, B, S)  # [B*S, 1, C]
        registers = expand_special_tokens(self.register_token, B, S)  # [B*S, R, C]
        tokens = torch.cat([camera, registers, pose, ray, patches], dim=1)  # [B*S, P', C]
        return self.alternate(tokens, batch=(B, S), grid=(h, w), layers=layers)


def _default_point_head() -> DPTHeadConfig:
    return DPTHeadConfig(output_dim=4, activation="inv_log")


def _default_normal_head() -> DPTHeadConfig:
    return DPTHeadConfig(output_dim=4, activation="norm")


@dataclass(frozen=True, kw_only=True)
class WorldMirrorConfig:
    """The WorldMirror model without its Gaussian-splatting branch (defaults: WorldMirror 1.0).

    Attributes:
        aggregator: VGGT's trunk settings (``aa_block_size`` must be 1).
        out_indices: the layers the backbone returns and the DPT heads read (the "taps").
        target_tap: position in ``out_indices`` of the tap Z3D diffuses (layer 17).
        depth_head / point_head / normal_head / camera_head: None leaves that head out.
    """

    aggregator: AggregatorConfig = AggregatorConfig()
    out_indices: tuple[int, ...] = (4, 11, 17, 23)
    target_tap: int = 2
    depth_head: DPTHeadConfig | None = DPTHeadConfig()
    point_head: DPTHeadConfig | None = field(default_factory=_default_point_head)
    normal_head: DPTHeadConfig | None = field(default_factory=_default_normal_head)
    camera_head: CameraHeadConfig | None = CameraHeadConfig()

    def __post_init__(self) -> None:
        check_taps_and_heads(
            "WorldMirrorConfig",
            self.aggregator,
            self.out_indices,
            self.target_tap,
            dpt_heads={
                "depth_head": self.depth_head,
                "point_head": self.point_head,
                "normal_head": self.normal_head,
            },
            camera_head=self.camera_head,
        )


@dataclass(frozen=True)
class WorldMirrorOutput:
    """Everything ``WorldMirror.forward`` predicts; heads left out give None.

    Shapes: pose_enc B S 9; pose_enc_list L B S 9; depth, depth_conf B S H W;
    world_points, normals B S H W 3; world_points_conf, normals_conf B S H W.
    """

    tokens: BackboneTokens
    pose_enc: torch.Tensor | None
    pose_enc_list: tuple[torch.Tensor, ...] | None
    depth: torch.Tensor | None
    depth_conf: torch.Tensor | None
    world_points: torch.Tensor | None
    world_points_conf: torch.Tensor | None
    normals: torch.Tensor | None
    normals_conf: torch.Tensor | None


class WorldMirror(VGGTHeads, TokenLayout, nn.Module):
    """WorldMirror, our implementation; implements :class:`z3d.backbones.base.TokenBackbone`.

    Args:
        config: the model configuration.
    """

    def __init__(self, config: WorldMirrorConfig):
        super().__init__()
        self.config = config
        self.aggregator = WorldMirrorAggregator(config.aggregator)
        self.camera_head = CameraHead(config.camera_head) if config.camera_head else None
        self.depth_head = DPTHead(config.depth_head) if config.depth_head else None
        self.point_head = DPTHead(config.point_head) if config.point_head else None
        self.normal_head = DPTHead(config.normal_head) if config.normal_head else None

    def encode(
        self,
        images: torch.Tensor,
        *,
        return_all_layers: bool = False,
        priors: WorldMirrorPriors | None = None,
    ) -> BackboneTokens:
        """Images ``[B, S, 3, H, W]`` in [0, 1] (and optional priors) -> tokens at the DPT taps.

        ``special_tokens`` come from the last tap, as upstream's camera head reads the last
        returned layer.
        """
        all_idx = list(range(self.config.aggregator.depth))
        wanted = all_idx if return_all_layers else list(self.tap_layers)
        layers = dict(zip(wanted, self.aggregator(images, priors=priors, layers=wanted)))
        taps = tuple(layers[i] for i in self.tap_layers)
        return self._backbone_tokens(
            images,
            taps,
            special_from=taps[-1],
            all_layers=tuple(layers[i] for i in all_idx) if return_all_layers else None,
        )

    def decode_depth(self, patch_taps: Sequence[torch.Tensor], *, grid: tuple[int, int]) -> DepthPrediction:
        """Depth and confidence ``[B, S, H, W]`` from patch tokens at every tap (fp32 head)."""
        return self._decode_depth_with(self.depth_head, patch_taps, grid=grid, head_name="depth head")

    # -- full forward ------------------------------------------------------------------
    def forward(self, images: torch.Tensor, *, priors: WorldMirrorPriors | None = None) -> WorldMirrorOutput:
        """Run every head on ``images`` (``[B, S, 3, H, W]`` or ``[S, 3, H, W]``, RGB in [0, 1])."""
        if images.dim() == 4:
            images = images.unsqueeze(0)
        check_shapes(images=(images, "B S 3 H W"))
        tokens = self.encode(images, priors=priors)  # special tokens from the last tap
        return WorldMirrorOutput(tokens=tokens, **self._head_outputs(tokens, normals=self.normal_head))


# -- presets -------------------------------------------------------------------------------
def worldmirror_config() -> WorldMirrorConfig:
    """WorldMirror 1.0 (1544 checkpoint keys; 1477 without the GS branch z3d leaves out)."""
    return WorldMirrorConfig()


def worldmirror(*, device: torch.device | str | None = None) -> WorldMirror:
    """The full-size WorldMirror; under ``device="meta"`` it allocates nothing."""
    return build_model(WorldMirror, worldmirror_config(), device=device)


def worldmirror_tiny_config(*, embed_dim: int = 32, depth: int = 4, num_heads: int = 2) -> WorldMirrorConfig:
    """A tiny WorldMirror for tests (28-56 px inputs): same code path, four taps."""
    encoder = DinoV2Config(img_size=28, embed_dim=embed_dim, depth=1, num_heads=num_heads)
    agg = AggregatorConfig(embed_dim=embed_dim, depth=depth, num_heads=num_heads, image_encoder=encoder)
    dim = agg.token_dim
    taps = scaled_vggt_taps(depth)
    dpt = DPTHeadConfig(dim_in=dim, features=16, out_channels=(8, 16, 32, 32))
    return WorldMirrorConfig(
        aggregator=agg,
        out_indices=taps,
        depth_head=dpt,
        point_head=replace(dpt, output_dim=4, activation="inv_log"),
        normal_head=replace(dpt, output_dim=4, activation="norm"),
        camera_head=CameraHeadConfig(dim_in=dim, trunk_depth=1, num_heads=num_heads),
    )
