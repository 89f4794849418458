"""Multi-head cross-attention whose keys/values can be projected once and reused.

Z3D's denoiser attends from the noisy target tokens to the (clean, fixed) source tokens in
every block and in every one of the 50 sampling steps. The source tokens never change
during sampling, so :meth:`CrossAttention.project_context` computes the keys and values
once per sample and :meth:`CrossAttention.forward` accepts them instead of the context.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from z3d.utils.shapes import check_shapes


@dataclass(frozen=True, kw_only=True)
class CrossAttentionKV:
    """Projected (and, with QK-norm, normalised) keys and values of one cross-attention layer.

    Shapes:
        keys, values ``[B, heads, N, head_dim]`` with ``N`` context tokens.
    """

    keys: torch.Tensor
    values: torch.Tensor

    def repeat_batch(self, repeats: int) -> CrossAttentionKV:
        """Repeat every batch element ``repeats`` times (``repeat_interleave`` on dim 0)."""
        return CrossAttentionKV(
            keys=self.keys.repeat_interleave(repeats, dim=0),
            values=self.values.repeat_interleave(repeats, dim=0),
        )


class CrossAttention(nn.Module):
    """Queries from ``x``, keys/values from a context, ``F.scaled_dot_product_attention``.

    Args:
        width: query/output width ``D``.
        context_dim: width of the context tokens (defaults to ``width``).
        num_heads: number of heads; ``width`` must be divisible by it.
        qk_norm: per-head LayerNorm on queries and keys (as ``z3d.layers.attention``; SD3's
            stabiliser for large widths in mixed precision).
        qkv_bias: biases on the query/key/value projections.
        norm_eps: epsilon of the QK norm.

    Shapes:
        x ``[B, N, D]``, context ``[B, M, C_ctx]`` -> ``[B, N, D]``.
    """

    def __init__(
        self,
        width: int,
        *,
        context_dim: int | None = None,
        num_heads: int,
        qk_norm: bool = False,
        qkv_bias: bool = True,
        norm_eps: float = 1e-6,
    ) -> None:
        super().__init__()
        if width % num_heads != 0:
            raise ValueError(f"CrossAttention: width={width} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = width // num_heads
        context_dim = width if context_dim is None else context_dim
        self.to_q = nn.Linear(width, width, bias=qkv_bias)
        self.to_kv = nn.Linear(context_dim, 2 * width, bias=qkv_bias)
        self.proj = nn.Linear(width, width)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()

    def project_context(self, context: torch.Tensor) -> CrossAttentionKV:
        """Project context tokens to per-head keys and values (the cacheable part).

        Shapes:
            context ``[B, M, C_ctx]`` -> keys/values ``[B, heads, M, head_dim]``.
        """
        check_shapes(context=(context, "B M C"))
        batch, num_ctx, _ = context.shape
        kv = self.to_kv(context).reshape(batch, num_ctx, 2, self.num_heads, self.head_dim)
        kv = kv.permute(2, 0, 3, 1, 4)  # (2, B, heads, M, head_dim)
        return CrossAttentionKV(keys=self.k_norm(kv[0]), values=kv[1])

    def forward(
        self,
        x: torch.Tensor,
        *,
        context: torch.Tensor | None = None,
        kv: CrossAttentionKV | None = None,
    ) -> torch.Tensor:
        """Attend from ``x`` to the context; pass exactly one of ``context`` and ``kv``.

        Args:
            x: query tokens.
            context: raw context tokens (keys/values are projected here).
            kv: keys/values from :meth:`project_context` (projected once, reused).

        Returns:
            The attention output after the output projection.

        Shapes:
            x ``[B, N, D]``, context ``[B, M, C_ctx]`` -> ``[B, N, D]``.
        """
        if (context is None) == (kv is None):
            raise ValueError("CrossAttention: pass exactly one of context= and kv=")
        if kv is None:
            kv = self.project_context(context)
        check_shapes(x=(x, "B N D"), keys=(kv.keys, f"B {self.num_heads} M {self.head_dim}"))
        batch, num_tokens, width = x.shape
        q = self.to_q(x).reshape(batch, num_tokens, self.num_heads, self.head_dim).transpose(1, 2)
        q = self.q_norm(q)  # (B, heads, N, head_dim)
        keys, values = kv.keys, kv.values
        if keys.dtype != q.dtype:
            # A cache built outside autocast (fp32) used inside it (bf16 queries), or the reverse.
            keys, values = keys.to(q.dtype), values.to(q.dtype)
        out = F.scaled_dot_product_attention(q, keys, values)  # (B, heads, N, head_dim)
        out = out.transpose(1, 2).reshape(batch, num_tokens, width)  # (B, N, D)
        return self.proj(out)
