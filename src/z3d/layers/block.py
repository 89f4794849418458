"""Pre-norm transformer block: ``x + ls1(attn(norm1 x))``, then ``x + ls2(mlp(norm2 x))``."""

from __future__ import annotations

import torch
from torch import nn

from z3d.layers.attention import Attention
from z3d.layers.layer_scale import LayerScale
from z3d.layers.mlp import Mlp
from z3d.layers.rope import RotaryEmbedding2D


class Block(nn.Module):
    """The block shared by DINOv2, the VGGT aggregator and the VGGT camera trunk.

    Args:
        dim: token width.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width / dim.
        norm_eps: LayerNorm eps (1e-6 in DINOv2, 1e-5 in the aggregator and camera head).
        init_values: LayerScale init (None disables LayerScale).
        qk_norm: per-head LayerNorm on q and k.
        rope: rotary embedding or None.
        bias: bias on qkv, proj and the MLP linears.
        mask_k_bias: VGGT-Ω's masked key bias.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        mlp_ratio: float = 4.0,
        norm_eps: float = 1e-5,
        init_values: float | None = None,
        qk_norm: bool = False,
        rope: RotaryEmbedding2D | None = None,
        bias: bool = True,
        mask_k_bias: bool = False,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(
            dim,
            num_heads,
            qkv_bias=bias,
            proj_bias=bias,
            qk_norm=qk_norm,
            norm_eps=norm_eps,
            rope=rope,
            mask_k_bias=mask_k_bias,
        )
        self.ls1 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=bias)
        self.ls2 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        """``x`` [B, N, C] (RoPE positions ``pos`` [B, N, 2]) -> [B, N, C]."""
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        return x + self.ls2(self.mlp(self.norm2(x)))
