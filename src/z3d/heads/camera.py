"""VGGT's camera head: iterative refinement of the 9-d pose encoding (``camera_head.*``).

Facts: shared/spec/VGGT.md §5 and §11 item 13. The camera token of the last layer is
normalised once; each of the iterations modulates it (adaLN: shift, scale, gate) with an
embedding of the current *raw* estimate, runs the trunk across the S frames, and adds a
delta. FoV gets ReLU; translation and quaternion stay linear.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from z3d.layers.block import Block
from z3d.layers.mlp import Mlp
from z3d.utils.shapes import check_shapes

PoseActivation = Literal["linear", "relu", "exp"]


@dataclass(frozen=True, kw_only=True)
class CameraHeadConfig:
    """Camera head hyper-parameters (defaults: VGGT-1B). ``dim_in`` is 2C."""

    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    num_iterations: int = 4
    target_dim: int = 9  # absT_quaR_FoV
    trans_act: PoseActivation = "linear"
    quat_act: PoseActivation = "linear"
    fl_act: PoseActivation = "relu"


def _act(x: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "linear":
        return x
    if kind == "relu":
        return F.relu(x)
    if kind == "exp":
        return torch.exp(x)
    raise ValueError(f"camera head: unknown activation {kind!r}")


class CameraHead(nn.Module):
    """Predicts ``absT_quaR_FoV`` pose encodings from the camera tokens.

    Args:
        config: the head hyper-parameters.
    """

    def __init__(self, config: CameraHeadConfig):
        super().__init__()
        self.config = config
        c = config
        self.trunk = nn.Sequential(
            *(
                Block(c.dim_in, c.num_heads, mlp_ratio=c.mlp_ratio, init_values=c.init_values)
                for _ in range(c.trunk_depth)
            )
        )
        self.token_norm = nn.LayerNorm(c.dim_in)
        self.trunk_norm = nn.LayerNorm(c.dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, c.target_dim))
        self.embed_pose = nn.Linear(c.target_dim, c.dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(c.dim_in, 3 * c.dim_in))
        self.adaln_norm = nn.LayerNorm(c.dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(c.dim_in, c.dim_in // 2, c.target_dim)

    def _activate(self, pred: torch.Tensor) -> torch.Tensor:
        c = self.config
        return torch.cat(
            [
                _act(pred[..., :3], c.trans_act),
                _act(pred[..., 3:7], c.quat_act),
                _act(pred[..., 7:], c.fl_act),
            ],
            dim=-1,
        )

    def forward(
        self, camera_tokens: torch.Tensor, *, num_iterations: int | None = None
    ) -> list[torch.Tensor]:
        """Refine the pose encoding.

        Args:
            camera_tokens: each frame's camera token from the last aggregator layer.
            num_iterations: refinement steps (config default when None).

        Returns:
            One activated ``[B, S, 9]`` encoding per iteration; the last is the prediction.

        Shapes:
            camera_tokens: B S C
        """
        check_shapes(camera_tokens=(camera_tokens, "B S C"))
        B, S, _ = camera_tokens.shape
        tokens = self.token_norm(camera_tokens)  # [B, S, C]
        pred: torch.Tensor | None = None
        outputs = []
        for _ in range(num_iterations or self.config.num_iterations):
            if pred is None:
                cond = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1))  # [B, S, C]
            else:
                cond = self.embed_pose(pred.detach())  # the raw (un-activated) estimate
            shift, scale, gate = self.poseLN_modulation(cond).chunk(3, dim=-1)
            y = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            y = self.trunk(y)  # attends across the S frames
            delta = self.pose_branch(self.trunk_norm(y))  # [B, S, 9]
            pred = delta if pred is None else pred + delta
            outputs.append(self._activate(pred))
        return outputs
