"""What Z3D and the Depth Diffusion baseline share: a frozen encoder, a DiT, standardised flow matching.

Both diffuse a per-view token tensor ``[B, S_tgt, P, C]`` (Z3D: the 3DFM's target-tap tokens;
DD: log-depth patches) under the same objective and sampler; they differ in what the tokens
are and how they are decoded, which the subclasses add.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch
from torch import nn

from z3d.diffusion.dit import DiT, DiTConfig
from z3d.diffusion.normalization import TokenStandardizer
from z3d.diffusion.objective import flow_matching_loss
from z3d.diffusion.sampling import Solver, sample_tokens
from z3d.diffusion.schedules import FlowMatchingConfig


class FlowModelConfig(Protocol):
    """The fields :class:`FrozenEncoderFlowModel` reads from its subclass's config."""

    dit: DiTConfig
    flow: FlowMatchingConfig


class FrozenEncoderFlowModel(nn.Module):
    """A frozen encoder (the 3DFM), a trainable DiT denoiser and per-channel token statistics.

    Args:
        config: the subclass's configuration (``dit`` and ``flow`` are read here).
        backbone: the frozen encoder; kept in eval mode and without gradients.
        token_dim: channels of the diffused tokens (the standardiser's size).
    """

    def __init__(self, config: FlowModelConfig, backbone: nn.Module, *, token_dim: int) -> None:
        super().__init__()
        self.config = config
        self.backbone = backbone.eval().requires_grad_(False)
        self.denoiser = DiT(config.dit)
        self.standardizer = TokenStandardizer(token_dim)

    def train(self, mode: bool = True) -> FrozenEncoderFlowModel:
        super().train(mode)
        self.backbone.eval()  # frozen: never in training mode
        return self

    def standardized_on_cpu(self, tokens: torch.Tensor) -> torch.Tensor:
        """Raw tokens standardised as the targets are (on the statistics' device), back on the CPU.

        For tokens handed to the denoiser as conditioning (a warped or rendered view's), whose
        per-token features are built on the CPU.
        """
        return self.standardizer.normalize(tokens.float().to(self.standardizer.mean.device)).cpu()

    def flow_loss(
        self,
        sources: Sequence[torch.Tensor],
        x0_tokens: torch.Tensor,
        pose12: torch.Tensor,
        *,
        grid: tuple[int, int],
        generators: Sequence[torch.Generator],
        target_geometry: torch.Tensor | None = None,
        source_geometry: torch.Tensor | None = None,
        return_x0: bool = False,
        weighting: str = "velocity",
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Velocity MSE of one batch (one generator per sample: noise independent of batching).

        With ``return_x0``, also the implied clean tokens (standardised) and σ; ``weighting``
        ``"x0"``: the clean tokens' MSE instead; as :func:`~z3d.diffusion.objective.flow_matching_loss`.

        Shapes:
            sources ``L x [B, S_src, P, C_src]``, x0_tokens ``[B, S_tgt, P, C]``, pose12 ``[B, S_tgt, 12]``.
        """
        x0 = self.standardizer.normalize(x0_tokens.float())
        return flow_matching_loss(
            self.denoiser, x0, sources, pose12, grid=grid, generators=generators, flow=self.config.flow,
            target_geometry=target_geometry, source_geometry=source_geometry, return_x0=return_x0,
            weighting=weighting,
        )  # fmt: skip

    @torch.no_grad()
    def sample(
        self,
        sources: Sequence[torch.Tensor],
        pose12: torch.Tensor,
        *,
        grid: tuple[int, int],
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
        solver: Solver = "euler",
        use_cache: bool = True,
        target_geometry: torch.Tensor | None = None,
        source_geometry: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Sample de-standardised target tokens ``[B, S_tgt, P, C]`` (float32)."""
        tokens = sample_tokens(
            self.denoiser,
            sources=sources,
            pose12=pose12,
            grid=grid,
            config=self.config.flow,
            generator=generator,
            num_steps=num_steps,
            solver=solver,
            use_cache=use_cache,
            target_geometry=target_geometry,
            source_geometry=source_geometry,
        )
        return self.standardizer.denormalize(tokens)
