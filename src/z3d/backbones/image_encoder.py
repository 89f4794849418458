"""DINOv2 ViT with register tokens: VGGT's patch embedder (``aggregator.patch_embed.*``).

Facts: shared/spec/VGGT.md §3.1. The positional table is learned on a fixed grid and
resized bicubically (antialiased, fp32) to each input's patch grid; the cls entry is never
resized and the registers get no positional embedding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from z3d.layers.block import Block


@dataclass(frozen=True, kw_only=True)
class DinoV2Config:
    """DINOv2 ViT hyper-parameters (defaults: ViT-L/14 with 4 registers, as in VGGT-1B)."""

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    init_values: float = 1.0
    norm_eps: float = 1e-6
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0


class PatchEmbed(nn.Module):
    """A ``patch_size`` x ``patch_size`` stride-``patch_size`` conv, flattened row-major."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` [N, 3, H, W] -> [N, h*w, C]."""
        return self.proj(x).flatten(2).transpose(1, 2)  # [N, h*w, C]


class DinoV2(nn.Module):
    """DINOv2 ViT returning normalised patch tokens (``x_norm_patchtokens``).

    Args:
        config: the ViT hyper-parameters.
    """

    def __init__(self, config: DinoV2Config):
        super().__init__()
        self.config = config
        c = config
        if c.img_size % c.patch_size != 0:
            raise ValueError(
                f"DinoV2Config: img_size {c.img_size} is not a multiple of patch_size {c.patch_size}"
            )
        self.grid_size = c.img_size // c.patch_size
        self.patch_embed = PatchEmbed(c.patch_size, 3, c.embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.grid_size**2, c.embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, c.num_register_tokens, c.embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, c.embed_dim))  # used only by masked pre-training
        self.blocks = nn.ModuleList(
            Block(
                c.embed_dim,
                c.num_heads,
                mlp_ratio=c.mlp_ratio,
                norm_eps=c.norm_eps,
                init_values=c.init_values,
            )
            for _ in range(c.depth)
        )
        self.norm = nn.LayerNorm(c.embed_dim, eps=c.norm_eps)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)

    def interpolate_pos_encoding(self, h: int, w: int, *, is_square: bool) -> torch.Tensor:
        """The positional table resized to an ``h`` x ``w`` patch grid.

        Returns:
            ``[1, 1 + h*w, C]`` (cls entry first), in the parameter's dtype.
        """
        num_stored = self.pos_embed.shape[1] - 1
        if h * w == num_stored and is_square:
            return self.pos_embed
        pos_embed = self.pos_embed.float()
        cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:]
        side = int(math.sqrt(num_stored))
        dim = pos_embed.shape[-1]
        patch_pos = patch_pos.reshape(1, side, side, dim).permute(0, 3, 1, 2)  # [1, C, side, side]
        if self.config.interpolate_offset:
            offset = self.config.interpolate_offset
            kwargs = {"scale_factor": ((h + offset) / side, (w + offset) / side)}
        else:
            kwargs = {"size": (h, w)}
        patch_pos = F.interpolate(
            patch_pos,
            mode="bicubic",
            antialias=self.config.interpolate_antialias,
            align_corners=False,
            **kwargs,
        )  # [1, C, h, w]
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, h * w, dim)  # [1, h*w, C]
        return torch.cat([cls_pos, patch_pos], dim=1).to(self.pos_embed.dtype)  # [1, 1 + h*w, C]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Normalised images ``[N, 3, H, W]`` -> patch tokens ``[N, h*w, C]``."""
        N, _, H, W = images.shape
        ps = self.config.patch_size
        h, w = H // ps, W // ps
        x = self.patch_embed(images)  # [N, h*w, C]
        x = torch.cat([self.cls_token.expand(N, -1, -1), x], dim=1)  # [N, 1 + h*w, C]
        x = x + self.interpolate_pos_encoding(h, w, is_square=(H == W))
        registers = self.register_tokens.expand(N, -1, -1)
        x = torch.cat([x[:, :1], registers, x[:, 1:]], dim=1)  # [N, 1 + R + h*w, C]
        for block in self.blocks:
            x = block(x)
        x = self.norm(x)
        return x[:, 1 + self.config.num_register_tokens :]  # [N, h*w, C]
