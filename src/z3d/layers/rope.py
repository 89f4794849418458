"""2D rotary position embedding in VGGT's layout.

Facts (shared/spec/VGGT.md §3.3): head_dim is split in two halves, the first rotated by
the patch *row*, the second by the patch *column*; inside each half of width d', the
"rotate-half" convention pairs dim i with i + d'/2 and the inverse frequencies are
``base ** (-2j / d')``. Tables are built in float32 and angles cast to the token dtype
before cos/sin. Special tokens carry position (0, 0) and so are not rotated.
"""

from __future__ import annotations

import torch
from torch import nn


def patch_positions(num_frames: int, h: int, w: int, *, num_special: int, device=None) -> torch.Tensor:
    """Per-frame RoPE positions: special tokens at (0, 0), patches at (row + 1, col + 1).

    Returns:
        ``[num_frames, num_special + h*w, 2]`` int64 (row, col), row-major patch order.
    """
    rows = torch.arange(h, device=device)
    cols = torch.arange(w, device=device)
    grid = torch.cartesian_prod(rows, cols) + 1  # [h*w, 2] (row, col)
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    pos = torch.cat([special, grid], dim=0)  # [num_special + h*w, 2]
    return pos.unsqueeze(0).expand(num_frames, -1, -1)


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return torch.cat([-x[..., half:], x[..., :half]], dim=-1)


class RotaryEmbedding2D(nn.Module):
    """Applies VGGT's 2D RoPE to ``[B, heads, N, head_dim]`` queries or keys.

    Args:
        base: base frequency (100 in VGGT).
    """

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)

    def _tables(self, half_dim: int, max_pos: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        inv_freq = 1.0 / (self.base ** (torch.arange(0, half_dim, 2, device=device).float() / half_dim))
        positions = torch.arange(max_pos, device=device, dtype=inv_freq.dtype)
        angles = torch.einsum("p,f->pf", positions, inv_freq)  # [max_pos, half_dim/2]
        angles = torch.cat([angles, angles], dim=-1).to(dtype)  # [max_pos, half_dim]
        return angles.cos(), angles.sin()

    def _rotate_1d(
        self, x: torch.Tensor, pos: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
    ) -> torch.Tensor:
        cos_p = nn.functional.embedding(pos, cos)[:, None]  # [B, 1, N, half_dim]
        sin_p = nn.functional.embedding(pos, sin)[:, None]
        return x * cos_p + rotate_half(x) * sin_p

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Rotate ``x`` [B, heads, N, head_dim] by positions ``pos`` [B, N, 2] (row, col)."""
        if x.shape[-1] % 4 != 0:
            raise ValueError(f"RoPE2D: head_dim must be divisible by 4, got {x.shape[-1]}")
        half = x.shape[-1] // 2
        cos, sin = self._tables(half, int(pos.max()) + 1, x.device, x.dtype)
        rows, cols = x[..., :half], x[..., half:]
        rows = self._rotate_1d(rows, pos[..., 0], cos, sin)
        cols = self._rotate_1d(cols, pos[..., 1], cos, sin)
        return torch.cat([rows, cols], dim=-1)
