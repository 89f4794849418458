"""RotaryEmbedding2D: the one-pass rotation equals rotating each half on its own (VGGT's layout)."""

from __future__ import annotations

import pytest
import torch

from z3d.layers.rope import RotaryEmbedding2D, rotate_half


def _reference(rope: RotaryEmbedding2D, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Row half rotated by the row, column half by the column, each with rotate-half."""
    half = x.shape[-1] // 2
    cos, sin = rope._tables(half, int(pos.max()) + 1, x.device, x.dtype)

    def rotate(part: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        c, s = cos[p][:, None], sin[p][:, None]  # [B, 1, N, half]
        return part * c + rotate_half(part) * s

    return torch.cat([rotate(x[..., :half], pos[..., 0]), rotate(x[..., half:], pos[..., 1])], dim=-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
@pytest.mark.parametrize("head_dim", [8, 48])
def test_matches_the_per_half_rotation_exactly(dtype: torch.dtype, head_dim: int) -> None:
    rope = RotaryEmbedding2D(100.0)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 10, head_dim, generator=gen).to(dtype)
    pos = torch.randint(0, 7, (2, 10, 2), generator=gen)
    assert torch.equal(rope(x, pos), _reference(rope, x, pos))
    assert torch.equal(rope(x, pos), _reference(rope, x, pos))  # the cached tables give the same
    assert len(rope._table_cache) == 1


def test_rotation_is_norm_preserving_and_position_zero_is_identity() -> None:
    rope = RotaryEmbedding2D(100.0)
    x = torch.randn(1, 2, 6, 16, dtype=torch.float64)
    pos = torch.randint(0, 5, (1, 6, 2))
    out = rope(x, pos)
    assert torch.allclose(out.norm(dim=-1), x.norm(dim=-1))
    assert torch.equal(rope(x, torch.zeros_like(pos)), x)
    with pytest.raises(ValueError, match="divisible by 4"):
        rope(torch.randn(1, 1, 2, 6), torch.zeros(1, 2, 2, dtype=torch.long))
