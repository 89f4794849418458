"""Adaptive layer norm (adaLN-Zero) pieces of DiT (Peebles & Xie 2023, §3.2).

A conditioning vector ``c`` is mapped by ``SiLU -> Linear`` to ``num_chunks`` vectors
(shift, scale, gate, ...). The linear layer starts at zero, so every gate starts at 0 and
every gated residual branch is the identity at initialisation ("-Zero").

The modulation vectors have the shape of the tokens minus the token axis (-2), so one
conditioning vector per target view (``[B, S, D]``) modulates all ``P`` tokens of that view
(``[B, S, P, D]``), and the DiT layout ``[B, D]`` against ``[B, N, D]`` works the same way.
"""

from __future__ import annotations

import torch
from torch import nn


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Apply ``x * (1 + scale) + shift`` with the modulation broadcast over the token axis.

    Args:
        x: tokens.
        shift: additive modulation, ``x``'s shape without the token axis.
        scale: multiplicative modulation (around 1), same shape as ``shift``.

    Returns:
        The modulated tokens, shape of ``x``.

    Shapes:
        x ``[..., P, D]``, shift/scale ``[..., D]`` -> ``[..., P, D]``.
    """
    return x * (1 + scale.unsqueeze(-2)) + shift.unsqueeze(-2)


def gate(x: torch.Tensor, gate_values: torch.Tensor) -> torch.Tensor:
    """Scale a residual branch by its adaLN gate, broadcast over the token axis.

    Shapes:
        x ``[..., P, D]``, gate_values ``[..., D]`` -> ``[..., P, D]``.
    """
    return x * gate_values.unsqueeze(-2)


class AdaLNModulation(nn.Module):
    """``SiLU -> Linear(D, num_chunks * D)``, zero-initialised, split into ``num_chunks`` vectors.

    Args:
        width: conditioning and token width ``D``.
        num_chunks: how many modulation vectors to produce (DiT block: 6, final layer: 2).

    Shapes:
        c ``[..., D]`` -> ``num_chunks`` tensors ``[..., D]``.
    """

    def __init__(self, width: int, *, num_chunks: int) -> None:
        super().__init__()
        self.num_chunks = num_chunks
        self.linear = nn.Linear(width, num_chunks * width)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # adaLN-Zero: all shifts, scales and gates start at exactly 0.
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.linear(nn.functional.silu(c)).chunk(self.num_chunks, dim=-1)
