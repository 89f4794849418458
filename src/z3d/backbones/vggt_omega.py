"""VGGT-Ω: DINOv3 patch embed, frame / inter-frame attention, a camera head and a dense head.

Facts: shared/spec/VGGT.md §9. Module and parameter names follow the official checkpoint
(``aggregator.*``, ``camera_head.*``, ``dense_head.*``), so upstream state dicts load
strictly without a key remap; the optional text-alignment head (``text_alignment_head.*``)
is not built and is dropped explicitly on load. Per frame the tokens are
``[camera (1), registers (16), patches]`` (``patch_start_idx`` 17). Layer i runs a *frame*
block (axial RoPE on the patch tokens only) and an *inter-frame* block (no positional
encoding): full attention over all frames of a sample, except at the register-attention
indices, where only the ``S * 17`` special tokens attend across frames and the patch tokens
pass through unchanged. Layer i's output is ``concat(frame_i, inter_frame_i)`` (2C).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from z3d.backbones.aggregator import IMAGENET_MEAN, IMAGENET_STD, SpecialTokenLayout, expand_special_tokens
from z3d.backbones.base import (
    BackboneTokens,
    CameraPrediction,
    DepthPrediction,
    TokenLayout,
    build_model,
    camera_prediction,
    check_taps_and_heads,
    scaled_vggt_taps,
)
from z3d.backbones.dinov3 import AxialRotaryEmbedding, DinoV3, DinoV3Config, TableRotary
from z3d.heads.camera_omega import OmegaCameraHead, OmegaCameraHeadConfig
from z3d.heads.dense_omega import OmegaDenseHead, omega_dense_head_config
from z3d.heads.dpt import DPTHeadConfig
from z3d.layers.block import Block
from z3d.utils.shapes import check_shapes

# Upstream prefixes z3d does not build (the 256-px text checkpoint carries them).
OMEGA_DROP_PREFIXES = ("text_alignment_head.",)


@dataclass(frozen=True, kw_only=True)
class OmegaAggregatorConfig(SpecialTokenLayout):
    """Ω aggregator hyper-parameters (defaults: VGGT-Ω 1B).

    Attributes:
        register_attention_idx: inter-frame blocks in which only the special tokens attend
            across frames.
    """

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 16
    init_values: float = 0.01
    norm_eps: float = 1e-5
    rope_base: float = 100.0
    register_attention_idx: tuple[int, ...] = (2, 6, 9, 14, 20)
    image_mean: tuple[float, float, float] = IMAGENET_MEAN
    image_std: tuple[float, float, float] = IMAGENET_STD
    image_encoder: DinoV3Config = DinoV3Config()

    def __post_init__(self) -> None:
        if self.image_encoder.embed_dim != self.embed_dim:
            raise ValueError(
                f"OmegaAggregatorConfig: image_encoder.embed_dim {self.image_encoder.embed_dim} != embed_dim "
                f"{self.embed_dim}"
            )
        if self.embed_dim % self.num_heads != 0 or (self.embed_dim // self.num_heads) % 4 != 0:
            raise ValueError(
                f"OmegaAggregatorConfig: embed_dim {self.embed_dim} / num_heads {self.num_heads} must give a "
                "head_dim divisible by 4 (axial RoPE)"
            )
        bad = [i for i in self.register_attention_idx if not 0 <= i < self.depth]
        if bad or len(set(self.register_attention_idx)) != len(self.register_attention_idx):
            raise ValueError(
                f"OmegaAggregatorConfig.register_attention_idx {self.register_attention_idx} must be distinct "
                f"indices in 0..{self.depth - 1}"
            )


class OmegaAggregator(nn.Module):
    """DINOv3 patch embedding followed by ``depth`` frame / inter-frame block pairs.

    Args:
        config: the aggregator hyper-parameters.
    """

    def __init__(self, config: OmegaAggregatorConfig):
        super().__init__()
        self.config = config
        c = config
        self.patch_embed = DinoV3(c.image_encoder)
        self.rope_embed = AxialRotaryEmbedding(c.embed_dim // c.num_heads, base=c.rope_base)
        rotary = TableRotary()

        def make_block(rope: TableRotary | None) -> Block:
            return Block(
                c.embed_dim,
                c.num_heads,
                mlp_ratio=c.mlp_ratio,
                norm_eps=c.norm_eps,
                init_values=c.init_values,
                qk_norm=True,
                rope=rope,
                mask_k_bias=True,
            )

        self.frame_blocks = nn.ModuleList(make_block(rotary) for _ in range(c.depth))
        self.inter_frame_blocks = nn.ModuleList(make_block(None) for _ in range(c.depth))
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, c.embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, c.num_register_tokens, c.embed_dim) * 1e-6)

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalise ``[B, S, 3, H, W]`` images in [0, 1] (statistics from the config)."""
        mean = torch.tensor(self.config.image_mean, device=images.device, dtype=images.dtype).view(
            1, 1, 3, 1, 1
        )
        std = torch.tensor(self.config.image_std, device=images.device, dtype=images.dtype).view(
            1, 1, 3, 1, 1
        )
        return (images - mean) / std

    def inter_frame(self, idx: int, tokens: torch.Tensor, B: int, S: int) -> torch.Tensor:
        """Inter-frame block ``idx`` on ``tokens`` [B*S, P', C] -> [B*S, P', C].

        In a register-attention block only the special tokens of all S frames attend to each
        other; the patch tokens are returned as they came in.
        """
        P, C = tokens.shape[1:]
        block = self.inter_frame_blocks[idx]
        if idx in self.config.register_attention_idx:
            n = self.config.patch_start_idx
            special = tokens[:, :n].reshape(B, S * n, C)  # [B, S*17, C]
            special = block(special).reshape(B * S, n, C)  # [B*S, 17, C]
            return torch.cat([special, tokens[:, n:]], dim=1)  # [B*S, P', C]
        return block(tokens.reshape(B, S * P, C)).reshape(B * S, P, C)  # [B*S, P', C]

    @property
    def patch_start_idx(self) -> int:
        """Special tokens before the patches of each frame (camera + 16 registers)."""
        return self.config.patch_start_idx

    def forward(self, images: torch.Tensor, *, layers: Sequence[int] | None = None) -> list[torch.Tensor]:
        """Aggregate a batch of image sequences.

        Args:
            images: RGB in [0, 1]; H and W multiples of the patch size.
            layers: which layers to return (all when None); the others are not kept.

        Returns:
            One ``[B, S, patch_start_idx + h*w, 2C]`` tensor per requested layer, in order.

        Shapes:
            images: B S 3 H W
        """
        check_shapes(images=(images, "B S 3 H W"))
        B, S, _, H, W = images.shape
        ps = self.config.image_encoder.patch_size
        if H % ps or W % ps:
            raise ValueError(
                f"images: H={H}, W={W} must be multiples of the patch size {ps} (preprocess first)"
            )
        wanted = list(range(self.config.depth)) if layers is None else list(layers)
        bad = [i for i in wanted if not 0 <= i < self.config.depth]
        if bad or not wanted:
            raise ValueError(
                f"OmegaAggregator: layers {wanted} must be non-empty, in 0..{self.config.depth - 1}"
            )
        h, w = H // ps, W // ps
        x = self.normalize(images).reshape(B * S, 3, H, W)  # [B*S, 3, H, W]
        patches = self.patch_embed(x)  # [B*S, h*w, C]
        camera = expand_special_tokens(self.camera_token, B, S)  # [B*S, 1, C]
        registers = expand_special_tokens(self.register_token, B, S)  # [B*S, 16, C]
        tokens = torch.cat([camera, registers, patches], dim=1)  # [B*S, P', C]
        P, C = tokens.shape[1:]
        table = self.rope_embed.tables(h, w, num_prefix=self.config.patch_start_idx)  # [2, P', d]
        cached: dict[int, torch.Tensor] = {}
        for i in range(max(wanted) + 1):
            frame = self.frame_blocks[i](tokens, pos=table)  # [B*S, P', C]
            tokens = self.inter_frame(i, frame, B, S)  # [B*S, P', C]
            if i in wanted:
                cached[i] = torch.cat([frame, tokens], dim=-1).reshape(B, S, P, 2 * C)  # [B, S, P', 2C]
        return [cached[i] for i in wanted]


@dataclass(frozen=True, kw_only=True)
class VGGTOmegaConfig:
    """The whole VGGT-Ω model without the text-alignment head (defaults: VGGT-Ω 1B).

    Attributes:
        aggregator: the frame / inter-frame trunk (DINOv3 included).
        out_indices: the aggregator layers the dense head reads (the "taps").
        target_tap: position in ``out_indices`` of the tap Z3D diffuses (layer 17 at 1B).
        dense_head / camera_head: None leaves that head out.
    """

    aggregator: OmegaAggregatorConfig = OmegaAggregatorConfig()
    out_indices: tuple[int, ...] = (4, 11, 17, 23)
    target_tap: int = 2
    dense_head: DPTHeadConfig | None = field(default_factory=omega_dense_head_config)
    camera_head: OmegaCameraHeadConfig | None = OmegaCameraHeadConfig()

    def __post_init__(self) -> None:
        check_taps_and_heads(
            "VGGTOmegaConfig",
            self.aggregator,
            self.out_indices,
            self.target_tap,
            dpt_heads={"dense_head": self.dense_head},
            camera_head=self.camera_head,
        )


@dataclass(frozen=True)
class VGGTOmegaOutput:
    """Everything ``VGGTOmega.forward`` predicts; heads left out give None.

    Shapes: pose_enc B S 9; depth, depth_conf B S H W.
    """

    tokens: BackboneTokens
    pose_enc: torch.Tensor | None
    depth: torch.Tensor | None
    depth_conf: torch.Tensor | None


class VGGTOmega(TokenLayout, nn.Module):
    """VGGT-Ω, our implementation; implements :class:`z3d.backbones.base.TokenBackbone`.

    Args:
        config: the model configuration.
    """

    def __init__(self, config: VGGTOmegaConfig):
        super().__init__()
        self.config = config
        self.aggregator = OmegaAggregator(config.aggregator)
        self.camera_head = OmegaCameraHead(config.camera_head) if config.camera_head else None
        self.dense_head = OmegaDenseHead(config.dense_head) if config.dense_head else None

    def encode(self, images: torch.Tensor, *, return_all_layers: bool = False) -> BackboneTokens:
        """Images ``[B, S, 3, H, W]`` in [0, 1] -> tokens at the dense-head taps.

        Only the taps and the last layer (whose special tokens the camera head reads) are
        kept, unless ``return_all_layers``.
        """
        last = self.config.aggregator.depth - 1
        wanted = list(range(last + 1)) if return_all_layers else sorted({*self.tap_layers, last})
        layers = dict(zip(wanted, self.aggregator(images, layers=wanted)))
        return self._backbone_tokens(
            images,
            tuple(layers[i] for i in self.tap_layers),
            special_from=layers[last],
            all_layers=tuple(layers[i] for i in wanted) if return_all_layers else None,
        )

    def decode_depth(self, patch_taps: Sequence[torch.Tensor], *, grid: tuple[int, int]) -> DepthPrediction:
        """Depth and confidence ``[B, S, H, W]`` from patch tokens at every tap (fp32 head)."""
        return self._decode_depth_with(self.dense_head, patch_taps, grid=grid, head_name="dense head")

    def predict_cameras(self, tokens: BackboneTokens) -> CameraPrediction:
        """Cameras of every frame from the last layer's camera and register tokens."""
        if self.camera_head is None:
            raise ValueError("VGGTOmega.predict_cameras: this model was built without a camera head")
        pose_enc = self.camera_head(tokens.special_tokens.float())  # [B, S, 9]
        return camera_prediction(pose_enc, tokens.image_size)

    # -- full forward ------------------------------------------------------------------
    def forward(self, images: torch.Tensor) -> VGGTOmegaOutput:
        """Run both heads on ``images`` (``[B, S, 3, H, W]`` or ``[S, 3, H, W]``, RGB in [0, 1])."""
        if images.dim() == 4:
            images = images.unsqueeze(0)
        check_shapes(images=(images, "B S 3 H W"))
        tokens = self.encode(images)
        pose_enc = depth = depth_conf = None
        if self.camera_head is not None:
            pose_enc = self.camera_head(tokens.special_tokens.float())
        if self.dense_head is not None:
            pred = self.decode_depth(tokens.patch_taps(), grid=tokens.grid)
            depth, depth_conf = pred.depth, pred.conf
        return VGGTOmegaOutput(tokens=tokens, pose_enc=pose_enc, depth=depth, depth_conf=depth_conf)


# -- presets -------------------------------------------------------------------------------
def vggt_omega_config() -> VGGTOmegaConfig:
    """VGGT-Ω 1B (1411 checkpoint keys; the text checkpoint adds 71 ``text_alignment_head.*``)."""
    return VGGTOmegaConfig()


def vggt_omega_1b(*, device: torch.device | str | None = None) -> VGGTOmega:
    """The full-size VGGT-Ω; under ``device="meta"`` it allocates nothing."""
    return build_model(VGGTOmega, vggt_omega_config(), device=device)


def vggt_omega_tiny_config(*, embed_dim: int = 32, depth: int = 4, num_heads: int = 2) -> VGGTOmegaConfig:
    """A tiny VGGT-Ω for tests: same code path, four taps, one register-attention block."""
    encoder = DinoV3Config(embed_dim=embed_dim, depth=1, num_heads=num_heads)
    agg = OmegaAggregatorConfig(
        embed_dim=embed_dim,
        depth=depth,
        num_heads=num_heads,
        register_attention_idx=(1,),
        image_encoder=encoder,
    )
    dim = agg.token_dim
    taps = scaled_vggt_taps(depth)
    return VGGTOmegaConfig(
        aggregator=agg,
        out_indices=taps,
        dense_head=omega_dense_head_config(dim_in=dim, features=16, out_channels=(8, 16, 32, 32)),
        camera_head=OmegaCameraHeadConfig(dim_in=dim, trunk_depth=1, num_heads=num_heads),
    )
