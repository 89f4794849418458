"""Two-layer perceptron with exact (erf) GELU, key-compatible with ViT/VGGT ``mlp.fc1``/``mlp.fc2``."""

from __future__ import annotations

import torch
from torch import nn


class Mlp(nn.Module):
    """``fc2(gelu(fc1(x)))``.

    Args:
        in_features: input width.
        hidden_features: hidden width.
        out_features: output width (defaults to ``in_features``).
        bias: whether both linears carry a bias.
    """

    def __init__(
        self, in_features: int, hidden_features: int, out_features: int | None = None, *, bias: bool = True
    ):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()  # exact erf GELU, as VGGT / DINOv2
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))
