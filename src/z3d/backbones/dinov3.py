"""DINOv3-style ViT with axial RoPE and storage tokens: VGGT-Ω's patch embedder.

Facts: shared/spec/VGGT.md §9. Unlike DINOv2 there is no learned positional table: position
enters through an *axial* rotary embedding whose periods are a persistent buffer
(``rope_embed.periods``). Patch-centre coordinates are ``(idx + 0.5) / max(h, w)`` for rows
and columns alike, mapped to ``2c - 1``; the angle of period ``p`` is ``2π·c / p``. Angles
are laid out ``[row (d/4), col (d/4)]`` and tiled twice to the head width, then rotated with
"rotate-half" over the whole head (dim i pairs with i + d/2). The prefix tokens (cls and
storage here; camera and registers in the Ω aggregator) are not rotated. Every attention
has a masked key bias (``qkv.bias_mask``) and LayerNorms use eps 1e-5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from z3d.backbones.image_encoder import PatchEmbed
from z3d.layers.block import Block
from z3d.layers.rope import rotate_half


class AxialRotaryEmbedding(nn.Module):
    """Builds DINOv3's axial RoPE tables for a patch grid (holds the ``periods`` buffer).

    Args:
        head_dim: attention head width (divisible by 4).
        base: period base; ``periods[j] = base ** (4j / head_dim)`` (``100 ** (j/16)`` at 64).
    """

    def __init__(self, head_dim: int, *, base: float = 100.0):
        super().__init__()
        if head_dim % 4 != 0:
            raise ValueError(f"AxialRotaryEmbedding: head_dim must be divisible by 4, got {head_dim}")
        exponents = 2 * torch.arange(head_dim // 4, dtype=torch.float32) / (head_dim // 2)
        # Persistent: the upstream checkpoints carry it (``*.rope_embed.periods``).
        self.register_buffer("periods", base**exponents)
        self.head_dim = head_dim

    @staticmethod
    def grid_coords(h: int, w: int, *, device=None) -> torch.Tensor:
        """Patch-centre coordinates in [-1, 1], normalised by ``max(h, w)``.

        Returns:
            ``[h*w, 2]`` float32 (row, col), row-major patch order.
        """
        side = max(h, w)
        rows = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) / side
        cols = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) / side
        grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(h * w, 2)  # [h*w, 2]
        return 2.0 * grid - 1.0

    def angles(self, coords: torch.Tensor) -> torch.Tensor:
        """Rotation angles ``[N, head_dim]`` of coordinates ``[N, 2]`` (row, col), in float32."""
        periods = self.periods.float()
        angles = 2 * math.pi * coords.float()[:, :, None] / periods[None, None, :]  # [N, 2, d/4]
        angles = angles.flatten(1, 2)  # [N, d/2]: row angles, then col angles
        return angles.tile(2)  # [N, d]

    def tables(self, h: int, w: int, *, num_prefix: int) -> torch.Tensor:
        """The ``(cos, sin)`` table for ``num_prefix`` unrotated tokens followed by an h x w grid.

        Returns:
            ``[2, num_prefix + h*w, head_dim]`` float32; prefix rows are exactly cos 1, sin 0.
        """
        device = self.periods.device
        angles = self.angles(self.grid_coords(h, w, device=device))  # [h*w, d]
        cos = torch.cat([torch.ones(num_prefix, self.head_dim, device=device), angles.cos()], dim=0)  # [N, d]
        sin = torch.cat(
            [torch.zeros(num_prefix, self.head_dim, device=device), angles.sin()], dim=0
        )  # [N, d]
        return torch.stack([cos, sin], dim=0)  # [2, N, d]


class TableRotary(nn.Module):
    """Applies a precomputed ``(cos, sin)`` table to queries or keys (stateless, no keys).

    It plugs into :class:`z3d.layers.attention.Attention` as its ``rope``: the ``pos``
    argument that flows through the block is the table from
    :meth:`AxialRotaryEmbedding.tables` (the buffer stays with its owner, so the blocks get
    no ``rope`` keys of their own).
    """

    def forward(self, x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """Rotate ``x`` [B, heads, N, head_dim] by ``table`` [2, N, head_dim]."""
        if table.dim() != 3 or table.shape[0] != 2 or table.shape[1:] != x.shape[-2:]:
            raise ValueError(
                f"TableRotary: table {tuple(table.shape)} does not match tokens {tuple(x.shape)} (want [2, N, d])"
            )
        cos, sin = table.to(x.dtype).unbind(0)  # [N, d] each
        return x * cos + rotate_half(x) * sin


@dataclass(frozen=True, kw_only=True)
class DinoV3Config:
    """DINOv3-style ViT hyper-parameters (defaults: VGGT-Ω's ViT-L/16)."""

    patch_size: int = 16
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_storage_tokens: int = 4
    init_values: float = 1e-5
    norm_eps: float = 1e-5
    rope_base: float = 100.0

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads != 0 or (self.embed_dim // self.num_heads) % 4 != 0:
            raise ValueError(
                f"DinoV3Config: embed_dim {self.embed_dim} / num_heads {self.num_heads} must give a head_dim "
                "divisible by 4 (axial RoPE)"
            )


class DinoV3(nn.Module):
    """DINOv3-style ViT returning normalised patch tokens (``x_norm_patchtokens``).

    Args:
        config: the ViT hyper-parameters.
    """

    def __init__(self, config: DinoV3Config):
        super().__init__()
        self.config = config
        c = config
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.embed_dim))
        self.storage_tokens = nn.Parameter(torch.zeros(1, c.num_storage_tokens, c.embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, c.embed_dim))  # used only by masked pre-training
        self.patch_embed = PatchEmbed(c.patch_size, 3, c.embed_dim)
        self.rope_embed = AxialRotaryEmbedding(c.embed_dim // c.num_heads, base=c.rope_base)
        rotary = TableRotary()
        self.blocks = nn.ModuleList(
            Block(
                c.embed_dim,
                c.num_heads,
                mlp_ratio=c.mlp_ratio,
                norm_eps=c.norm_eps,
                init_values=c.init_values,
                rope=rotary,
                mask_k_bias=True,
            )
            for _ in range(c.depth)
        )
        self.norm = nn.LayerNorm(c.embed_dim, eps=c.norm_eps)
        nn.init.normal_(self.cls_token, std=0.02)
        nn.init.normal_(self.storage_tokens, std=0.02)

    @property
    def num_prefix_tokens(self) -> int:
        """cls + storage tokens before the patches (not rotated, dropped from the output)."""
        return 1 + self.config.num_storage_tokens

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Normalised images ``[N, 3, H, W]`` -> patch tokens ``[N, h*w, C]``."""
        N, _, H, W = images.shape
        ps = self.config.patch_size
        h, w = H // ps, W // ps
        x = self.patch_embed(images)  # [N, h*w, C]
        prefix = [self.cls_token.expand(N, -1, -1), self.storage_tokens.expand(N, -1, -1)]
        x = torch.cat([*prefix, x], dim=1)  # [N, 1 + R + h*w, C]
        table = self.rope_embed.tables(h, w, num_prefix=self.num_prefix_tokens)  # [2, N_tok, d]
        for block in self.blocks:
            x = block(x, pos=table)
        x = self.norm(x)
        return x[:, self.num_prefix_tokens :]  # [N, h*w, C]
