"""VGGT's alternating-attention aggregator (``aggregator.*``).

Facts: shared/spec/VGGT.md §3. Per frame the token sequence is
``[camera (1), registers (R), patches (h*w)]``; layer i alternates a *frame* block (each
frame attends to itself) and a *global* block (all frames of a sample attend jointly), and
its output is ``concat(frame_i, global_i)`` on channels (2C).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from z3d.backbones.image_encoder import DinoV2, DinoV2Config
from z3d.layers.block import Block
from z3d.layers.rope import RotaryEmbedding2D, patch_positions
from z3d.utils.shapes import check_shapes

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class SpecialTokenLayout:
    """The token layout of a VGGT-family aggregator config (VGGT, WorldMirror, VGGT-Ω).

    Each frame holds a camera token and ``num_register_tokens`` registers before its patches,
    and each output layer concatenates the frame-attention and the global-attention halves.
    """

    @property
    def patch_start_idx(self) -> int:
        """Index of the first patch token in each frame (camera + registers before it)."""
        return 1 + self.num_register_tokens

    @property
    def token_dim(self) -> int:
        """Width of each output layer: frame part and global (inter-frame) part concatenated."""
        return 2 * self.embed_dim


@dataclass(frozen=True, kw_only=True)
class AggregatorConfig(SpecialTokenLayout):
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
        if self.aa_block_size != 1:  # every released VGGT-family model alternates single blocks
            raise ValueError(
                f"AggregatorConfig: aa_block_size {self.aa_block_size} is not supported (only 1)"
            )


def expand_special_tokens(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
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

    @property
    def patch_start_idx(self) -> int:
        """Special tokens before the patches of each frame (camera + registers)."""
        return self.config.patch_start_idx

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

    def embed_patches(self, images: torch.Tensor) -> torch.Tensor:
        """Validated images ``[B, S, 3, H, W]`` -> DINO patch tokens ``[B*S, h*w, C]``."""
        check_shapes(images=(images, "B S 3 H W"))
        B, S, _, H, W = images.shape
        ps = self.config.image_encoder.patch_size
        if H % ps or W % ps:
            raise ValueError(
                f"images: H={H}, W={W} must be multiples of the patch size {ps} (preprocess first)"
            )
        return self.patch_embed(self.normalize(images).reshape(B * S, 3, H, W))  # [B*S, h*w, C]

    def alternate(
        self,
        tokens: torch.Tensor,
        *,
        batch: tuple[int, int],
        grid: tuple[int, int],
        layers: Sequence[int] | None = None,
    ) -> list[torch.Tensor]:
        """Run the frame/global block pairs over assembled tokens ``[B*S, P', C]``.

        Args:
            tokens: special tokens then patches, per frame.
            batch: ``(B, S)``.
            grid: the patch grid ``(h, w)``.
            layers: which layer outputs to keep (all when None); blocks past the last are skipped.

        Returns:
            ``concat(frame_i, global_i)`` ``[B, S, P', 2C]`` for each kept layer, in order.
        """
        B, S = batch
        P, C = tokens.shape[1:]
        wanted = list(range(self.config.depth)) if layers is None else list(layers)
        if not wanted or any(not 0 <= i < self.config.depth for i in wanted):
            raise ValueError(
                f"Aggregator: layers {wanted} must be non-empty and lie in 0..{self.config.depth - 1}"
            )
        pos = pos_global = None
        if self.rope is not None:
            pos = patch_positions(B * S, *grid, num_special=P - grid[0] * grid[1], device=tokens.device)
            pos_global = pos.reshape(B, S * P, 2)  # global attention reuses the per-frame positions
        outputs: dict[int, torch.Tensor] = {}
        for i in range(max(wanted) + 1):
            frame = self.frame_blocks[i](
                tokens.reshape(B * S, P, C), pos=pos
            )  # [B*S, P', C] each frame alone
            tokens = self.global_blocks[i](frame.reshape(B, S * P, C), pos=pos_global)  # [B, S*P', C] jointly
            if i in wanted:
                outputs[i] = torch.cat(
                    [frame.reshape(B, S, P, C), tokens.reshape(B, S, P, C)], dim=-1
                )  # [B, S, P', 2C]
        return [outputs[i] for i in wanted]

    def forward(self, images: torch.Tensor, *, layers: Sequence[int] | None = None) -> list[torch.Tensor]:
        """Aggregate a batch of image sequences.

        Args:
            images: RGB in [0, 1]; H and W multiples of the patch size.
            layers: which layers to return (all when None).

        Returns:
            One tensor per layer, each ``[B, S, patch_start_idx + h*w, 2C]``.

        Shapes:
            images: B S 3 H W
        """
        patches = self.embed_patches(images)  # [B*S, h*w, C]
        B, S, _, H, W = images.shape
        ps = self.config.image_encoder.patch_size
        camera = expand_special_tokens(self.camera_token, B, S)  # [B*S, 1, C]
        registers = expand_special_tokens(self.register_token, B, S)  # [B*S, R, C]
        tokens = torch.cat([camera, registers, patches], dim=1)  # [B*S, P', C]
        return self.alternate(tokens, batch=(B, S), grid=(H // ps, W // ps), layers=layers)
