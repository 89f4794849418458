"""Multi-head self-attention with optional qk-norm, RoPE and a masked key bias."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from z3d.layers.rope import RotaryEmbedding2D


class Attention(nn.Module):
    """Fused-qkv self-attention (``attn.qkv`` / ``attn.proj`` keys, q|k|v thirds head-major).

    Args:
        dim: token width.
        num_heads: number of heads (``dim`` must divide evenly).
        qkv_bias: bias on the fused qkv projection.
        proj_bias: bias on the output projection.
        qk_norm: LayerNorm over head_dim on q and k (``q_norm`` / ``k_norm``) before RoPE.
        norm_eps: eps of the qk-norm LayerNorms.
        rope: a 2D rotary embedding applied to q and k, or None.
        mask_k_bias: multiply the qkv bias by a persistent ``qkv.bias_mask`` buffer that is 0 on
            the key third (VGGT-Ω's "masked K-bias").
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: RotaryEmbedding2D | None = None,
        mask_k_bias: bool = False,
    ):
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"Attention: dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        if mask_k_bias:
            mask = torch.ones(3 * dim)
            mask[dim : 2 * dim] = 0.0
            self.qkv.register_buffer("bias_mask", mask)
        self.mask_k_bias = mask_k_bias
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.rope = rope

    def _qkv(self, x: torch.Tensor) -> torch.Tensor:
        if self.mask_k_bias and self.qkv.bias is not None:
            return F.linear(x, self.qkv.weight, self.qkv.bias * self.qkv.bias_mask)
        return self.qkv(x)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        """Self-attention over ``x`` [B, N, C]; ``pos`` [B, N, 2] are RoPE positions."""
        B, N, C = x.shape
        qkv = self._qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim)  # [B, N, 3, heads, hd]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x [B, heads, N, hd]
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            if pos is None:
                raise ValueError("Attention: RoPE is configured but no positions were given")
            q, k = self.rope(q, pos), self.rope(k, pos)
        x = F.scaled_dot_product_attention(q, k, v)  # [B, heads, N, hd]
        x = x.transpose(1, 2).reshape(B, N, C)  # [B, N, C]
        return self.proj(x)
