"""AdamW and the warm-up / constant / linear-decay schedule of DECISIONS §8."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True, kw_only=True)
class OptimConfig:
    """Optimiser and schedule (defaults: DECISIONS §8)."""

    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    warmup_frac: float = 0.10
    constant_until_frac: float = 0.30

    def __post_init__(self) -> None:
        if not 0.0 <= self.warmup_frac <= self.constant_until_frac <= 1.0:
            raise ValueError(
                f"OptimConfig: need 0 <= warmup_frac ({self.warmup_frac}) <= constant_until_frac "
                f"({self.constant_until_frac}) <= 1"
            )


def lr_factor(step: int, total_steps: int, config: OptimConfig) -> float:
    """Multiplier of the base LR after ``step`` optimiser steps (linear warm-up, hold, linear decay to 0)."""
    warm = config.warmup_frac * total_steps
    hold = config.constant_until_frac * total_steps
    if step < warm:
        return (step + 1) / warm
    if step < hold:
        return 1.0
    return max(0.0, (total_steps - step) / max(1.0, total_steps - hold))


def build_optimizer(
    model: nn.Module, config: OptimConfig, *, total_steps: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW over the trainable parameters and its LR schedule."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("build_optimizer: the model has no trainable parameters")
    optimizer = torch.optim.AdamW(params, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, total_steps, config))
    return optimizer, scheduler
