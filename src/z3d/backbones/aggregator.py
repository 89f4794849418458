"""VGGT's alternating-attention aggregator (``aggregator.*``).

Facts: shared/spec/VGGT.md §3. Per frame the token sequence is
``[camera (1), registers (R), patches (h*w)]``; layer i alternates a *frame* block (each
frame attends to itself) and a *global* block (all frames of a sample attend jointly), and
its output is ``concat(frame_i, global_i)`` on channels (2C).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from z3d.backbones.image_encoder import DinoV2, DinoV2Config
from z3d.layers.block import Block
from z3d.layers.rope import RotaryEmbedding2D, patch_positions
from z3d.utils.shapes import check_shapes

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True, kw_only=True)
class AggregatorConfig:
    """Aggregator hyper-parameters (defaults: VGGT-1B)."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01
    norm_eps: float = 1e-5
    aa_block_size: int = 1
    image_mean: tuple[float, float, float] = IMAGENET_MEAN
    image_std: tuple[float, float, float] = IMAGENET_STD
    image_encoder: DinoV2Config = DinoV2Config()

    def __post_init__(self) -> None:
        if self.image_encoder.embed_dim != self.embed_dim:
            raise ValueError(
                f"AggregatorConfig: image_encoder.embed_dim {self.image_encoder.embed_dim} != embed_dim {self.embed_dim}"
            )
        if self.depth % self.aa_block_size != 0:
            raise ValueError(
                f"AggregatorConfig: depth {self.depth} not divisible by aa_block_size {self.aa_block_size}"
            )

    @property
    def patch_start_idx(self) -> int:
        """Index of the first patch token in each frame (camera + registers before it)."""
        return 1 + self.num_register_tokens

    @property
    def token_dim(self) -> int:
        """Width of each output layer: frame part and global part concatenated."""
        return 2 * self.embed_dim


def _expand_special(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """``[1, 2, X, C]`` -> ``[B*S, X, C]``: index 0 for each sequence's first frame, 1 for the rest."""
    first = token[:, :1].expand(B, 1, *token.shape[2:])  # [B, 1, X, C]
    others = token[:, 1:].expand(B, S - 1, *token.shape[2:])  # [B, S-1, X, C]
    return torch.cat([first, others], dim=1).reshape(B * S, *token.shape[2:])  # [B*S, X, C]


class Aggregator(nn.Module):
    """DINOv2 patch embedding followed by ``depth`` frame/global block pairs.

    Args:
        config: the aggregator hyper-parameters.
    """

    def __init__(self, config: AggregatorConfig):
        super().__init__()
        self.config = config
        c = config
        self.patch_embed = DinoV2(c.image_encoder)
        self.rope = RotaryEmbedding2D(c.rope_freq) if c.rope_freq > 0 else None

        def make_block() -> Block:
            return Block(
                c.embed_dim,
                c.num_heads,
                mlp_ratio=c.mlp_ratio,
                norm_eps=c.norm_eps,
                init_values=c.init_values,
                qk_norm=c.qk_norm,
                rope=self.rope,
            )

        self.frame_blocks = nn.ModuleList(make_block() for _ in range(c.depth))
        self.global_blocks = nn.ModuleList(make_block() for _ in range(c.depth))
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, c.embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, c.num_register_tokens, c.embed_dim) * 1e-6)

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalise ``[B, S, 3, H, W]`` images in [0, 1].

        The statistics come from the config rather than buffers, so a model built on the meta
        device and loaded with ``assign=True`` has nothing left to materialise.
        """
        mean = torch.tensor(self.config.image_mean, device=images.device, dtype=images.dtype).view(
            1, 1, 3, 1, 1
        )
        std = torch.tensor(self.config.image_std, device=images.device, dtype=images.dtype).view(
            1, 1, 3, 1, 1
        )
        return (images - mean) / std

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Aggregate a batch of image sequences.

        Args:
            images: RGB in [0, 1]; H and W multiples of the patch size.

        Returns:
            One tensor per layer, each ``[B, S, patch_start_idx + h*w, 2C]``.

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
        h, w = H // ps, W // ps
        x = self.normalize(images).reshape(B * S, 3, H, W)  # [B*S, 3, H, W]
        patches = self.patch_embed(x)  # [B*S, h*w, C]
        C = patches.shape[-1]
        camera = _expand_special(self.camera_token, B, S)  # [B*S, 1, C]
        registers = _expand_special(self.register_token, B, S)  # [B*S, R, C]
        tokens = torch.cat([camera, registers, patches], dim=1)  # [B*S, P', C]
        P = tokens.shape[1]
        pos = None
        if self.rope is not None:
            pos = patch_positions(B * S, h, w, num_special=self.config.patch_start_idx, device=images.device)
        outputs: list[torch.Tensor] = []
        bs = self.config.aa_block_size
        for start in range(0, self.config.depth, bs):
            frame_out, global_out = [], []
            tokens = tokens.reshape(B * S, P, C)  # frame attention: each frame alone
            for block in self.frame_blocks[start : start + bs]:
                tokens = block(tokens, pos=pos)
                frame_out.append(tokens.reshape(B, S, P, C))
            tokens = tokens.reshape(B, S * P, C)  # global attention: all frames jointly
            pos_global = None if pos is None else pos.reshape(B, S * P, 2)
            for block in self.global_blocks[start : start + bs]:
                tokens = block(tokens, pos=pos_global)
                global_out.append(tokens.reshape(B, S, P, C))
            outputs.extend(torch.cat([f, g], dim=-1) for f, g in zip(frame_out, global_out))  # [B, S, P', 2C]
        return outputs
