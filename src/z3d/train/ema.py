"""Exponential moving average of the trainable weights (evaluation uses the EMA)."""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    """``shadow = d * shadow + (1 - d) * param`` after every optimiser step.

    With ``warmup`` the decay of update ``n`` (1-based) is ``d = min(decay, (1 + n) / (10 + n))``
    (the usual EMA warm-up), so the average forgets the random initialisation within a few
    dozen steps; without it ``d = decay`` from the first step, and a run of ``N`` steps keeps a
    weight of ``decay**N`` on its initial weights (0.45 for 400 steps at 0.998).

    Checkpointable through ``state_dict`` / ``load_state_dict`` (accelerate's
    ``register_for_checkpointing``).
    """

    def __init__(self, model: nn.Module, *, decay: float, warmup: bool = False):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA: decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.warmup = warmup
        self.shadow = {k: p.detach().clone().float() for k, p in model.named_parameters() if p.requires_grad}
        self.num_updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.num_updates += 1
        decay = self.current_decay()
        for k, p in model.named_parameters():
            if k in self.shadow:
                self.shadow[k].lerp_(p.detach().float(), 1.0 - decay)

    def current_decay(self) -> float:
        """The decay of the latest update (``num_updates`` counts it)."""
        if not self.warmup:
            return self.decay
        n = self.num_updates
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Write the averaged weights into ``model`` (same architecture)."""
        for k, p in model.named_parameters():
            if k in self.shadow:
                p.copy_(self.shadow[k].to(p.dtype))

    def state_dict(self) -> dict:
        return {"decay": self.decay, "num_updates": self.num_updates, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        missing = set(self.shadow) ^ set(state["shadow"])
        if missing:
            raise ValueError(f"EMA.load_state_dict: parameter names differ: {sorted(missing)[:5]}")
        self.decay = state["decay"]
        self.num_updates = state["num_updates"]
        self.shadow = {k: v.clone().float() for k, v in state["shadow"].items()}
