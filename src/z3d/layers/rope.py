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

    The cos/sin tables depend only on ``(head_dim, max position, device, dtype)`` and are
    kept between calls (they were rebuilt for q and for k in every block of every sampling
    step). Both halves are rotated in one pass: ``x·cos + swap(x)·sin±``, where ``swap``
    exchanges the two quarters of each half and the rotate-half sign is folded into the sin
    table, which is elementwise the same arithmetic as rotating each half on its own.

    Args:
        base: base frequency (100 in VGGT).
    """

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)
        self._table_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _tables(self, half_dim: int, max_pos: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        inv_freq = 1.0 / (self.base ** (torch.arange(0, half_dim, 2, device=device).float() / half_dim))
        positions = torch.arange(max_pos, device=device, dtype=inv_freq.dtype)
        angles = torch.einsum("p,f->pf", positions, inv_freq)  # [max_pos, half_dim/2]
        angles = torch.cat([angles, angles], dim=-1).to(dtype)  # [max_pos, half_dim]
        return angles.cos(), angles.sin()

    def _signed_tables(self, half_dim: int, max_pos: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """``cos`` and ``sin`` with rotate-half's minus on the first quarter, cached."""
        key = (half_dim, max_pos, torch.device(device), dtype, torch.is_inference_mode_enabled())
        tables = self._table_cache.get(key)
        if tables is None:
            cos, sin = self._tables(half_dim, max_pos, device, dtype)
            quarter = half_dim // 2
            sin = torch.cat([-sin[:, :quarter], sin[:, quarter:]], dim=-1)  # [max_pos, half_dim]
            tables = self._table_cache[key] = (cos, sin)
        return tables

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Rotate ``x`` [B, heads, N, head_dim] by positions ``pos`` [B, N, 2] (row, col)."""
        if x.shape[-1] % 4 != 0:
            raise ValueError(f"RoPE2D: head_dim must be divisible by 4, got {x.shape[-1]}")
        half = x.shape[-1] // 2
        cos, sin = self._signed_tables(half, int(pos.max()) + 1, x.device, x.dtype)
        embed = nn.functional.embedding
        cos_p = torch.cat([embed(pos[..., 0], cos), embed(pos[..., 1], cos)], dim=-1)[
            :, None
        ]  # [B, 1, N, hd]
        sin_p = torch.cat([embed(pos[..., 0], sin), embed(pos[..., 1], sin)], dim=-1)[:, None]
        q = half // 2
        swapped = torch.cat([x[..., q:half], x[..., :q], x[..., half + q :], x[..., half : half + q]], dim=-1)
        return x * cos_p + swapped * sin_p
