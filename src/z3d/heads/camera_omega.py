"""VGGT-Ω's camera head: one pass over the special tokens, no iterative refinement.

Facts: shared/spec/VGGT.md §9. ``token_norm`` normalises *all* special tokens (camera and
registers) of every frame; a trunk of blocks (masked key bias, no qk-norm, no RoPE) attends
over those ``S * X`` tokens of a sample, so cameras communicate across views; each frame's
camera token (index 0) is normalised again (``trunk_norm``) and mapped to the 9-d
``absT_quaR_FoV`` encoding by ``camera_branch`` (Linear, GELU, Linear). Translation and
quaternion stay linear; the FoV is ``relu(x) + 0.01``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from z3d.layers.block import Block
from z3d.utils.shapes import check_shapes


@dataclass(frozen=True, kw_only=True)
class OmegaCameraHeadConfig:
    """Ω camera head hyper-parameters (defaults: VGGT-Ω 1B). ``dim_in`` is 2C."""

    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    target_dim: int = 9  # absT_quaR_FoV
    fov_floor: float = 0.01


class OmegaCameraHead(nn.Module):
    """Predicts ``absT_quaR_FoV`` pose encodings from the special tokens of the last layer.

    Args:
        config: the head hyper-parameters.
    """

    def __init__(self, config: OmegaCameraHeadConfig):
        super().__init__()
        self.config = config
        c = config
        self.token_norm = nn.LayerNorm(c.dim_in)
        self.trunk = nn.Sequential(
            *(
                Block(
                    c.dim_in, c.num_heads, mlp_ratio=c.mlp_ratio, init_values=c.init_values, mask_k_bias=True
                )
                for _ in range(c.trunk_depth)
            )
        )
        self.trunk_norm = nn.LayerNorm(c.dim_in)
        self.camera_branch = nn.Sequential(
            nn.Linear(c.dim_in, c.dim_in // 2), nn.GELU(), nn.Linear(c.dim_in // 2, c.target_dim)
        )

    def forward(self, special_tokens: torch.Tensor) -> torch.Tensor:
        """Predict one camera per frame.

        Args:
            special_tokens: camera token (index 0) and registers of every frame.

        Returns:
            ``[B, S, 9]``: t (3), quaternion xyzw (4), fov_h, fov_w (camera-from-world, OpenCV).

        Shapes:
            special_tokens: B S X C
        """
        check_shapes(special_tokens=(special_tokens, "B S X C"))
        B, S, X, C = special_tokens.shape
        tokens = self.token_norm(special_tokens).reshape(B, S * X, C)  # [B, S*X, C]
        tokens = self.trunk(tokens)  # attends across the frames of each sample
        camera = self.trunk_norm(tokens.reshape(B, S, X, C)[:, :, 0])  # [B, S, C]
        raw = self.camera_branch(camera)  # [B, S, 9]
        fov = F.relu(raw[..., 7:]) + self.config.fov_floor  # keeps the focal length finite
        return torch.cat([raw[..., :7], fov], dim=-1)  # [B, S, 9]
