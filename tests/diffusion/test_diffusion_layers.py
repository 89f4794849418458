"""The two layers the diffusion core owns: adaLN modulation and cacheable cross-attention."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.layers.adaln import AdaLNModulation, gate, modulate
from z3d.layers.cross_attention import CrossAttention


def test_modulate_broadcasts_per_view() -> None:
    x = torch.randn(2, 3, 5, 8)  # [B, S, P, D]
    shift, scale = torch.randn(2, 3, 8), torch.randn(2, 3, 8)  # one vector per view
    out = modulate(x, shift, scale)
    assert out.shape == x.shape
    assert torch.allclose(out[1, 2, 4], x[1, 2, 4] * (1 + scale[1, 2]) + shift[1, 2])
    assert torch.allclose(gate(x, scale)[0, 1, 3], x[0, 1, 3] * scale[0, 1])


def test_adaln_modulation_is_zero_at_init() -> None:
    mod = AdaLNModulation(8, num_chunks=6)
    chunks = mod(torch.randn(2, 3, 8))
    assert len(chunks) == 6 and all(c.shape == (2, 3, 8) for c in chunks)
    assert all(torch.count_nonzero(c) == 0 for c in chunks)


@pytest.mark.parametrize("qk_norm", [False, True])
def test_cross_attention_cached_equals_uncached_and_reference(qk_norm: bool) -> None:
    attn = CrossAttention(16, context_dim=12, num_heads=4, qk_norm=qk_norm)
    x, context = torch.randn(2, 7, 16), torch.randn(2, 9, 12)
    direct = attn(x, context=context)
    kv = attn.project_context(context)
    assert kv.keys.shape == (2, 4, 9, 4)
    assert torch.allclose(attn(x, kv=kv), direct, atol=1e-6)
    # reference: explicit softmax attention
    q = attn.q_norm(attn.to_q(x).reshape(2, 7, 4, 4).transpose(1, 2))
    weights = torch.softmax(q @ kv.keys.transpose(-1, -2) / math.sqrt(4), dim=-1)
    ref = attn.proj((weights @ kv.values).transpose(1, 2).reshape(2, 7, 16))
    assert torch.allclose(direct, ref, atol=1e-5)
    assert torch.allclose(attn(x.repeat_interleave(3, 0), kv=kv.repeat_batch(3))[::3], direct, atol=1e-6)


def test_cross_attention_raises() -> None:
    attn = CrossAttention(16, num_heads=4)
    x, context = torch.randn(2, 7, 16), torch.randn(2, 9, 16)
    with pytest.raises(ValueError, match="exactly one"):
        attn(x)
    with pytest.raises(ValueError, match="exactly one"):
        attn(x, context=context, kv=attn.project_context(context))
    with pytest.raises(ValueError, match="keys"):
        attn(x[:1], kv=attn.project_context(context))
    with pytest.raises(ValueError, match="num_heads"):
        CrossAttention(18, num_heads=4)
