"""The flow-matching training objective shared by Z3D and the Depth Diffusion baseline."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from z3d.diffusion.dit import DiT
from z3d.diffusion.schedules import (
    FlowMatchingConfig,
    add_noise,
    sample_training_sigmas,
    velocity_target,
    x0_from_velocity,
)

# How the flow term weighs the error over σ: the velocity MSE (the paper's), or the MSE of the
# clean estimate it implies, σ² times the velocity's (x̂0 − x0 = −σ·(v̂ − v)), every σ alike.
FLOW_LOSS_WEIGHTINGS = ("velocity", "x0")


def flow_matching_loss(
    denoiser: DiT,
    x0: torch.Tensor,
    sources: Sequence[torch.Tensor],
    pose12: torch.Tensor,
    *,
    grid: tuple[int, int],
    generators: Sequence[torch.Generator],
    flow: FlowMatchingConfig,
    target_geometry: torch.Tensor | None = None,
    source_geometry: torch.Tensor | None = None,
    return_x0: bool = False,
    weighting: str = "velocity",
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Velocity MSE of one batch, the objective of Z3D and of the Depth Diffusion baseline.

    One generator per sample draws its σ then its noise, so the noise does not depend on
    how samples are batched or spread over processes. α comes from the diffused tensor.

    Args:
        denoiser: the DiT.
        x0: clean (standardised) signal.
        sources: the conditioning taps.
        pose12: relative pose of every target view.
        grid: the target patch grid.
        generators: one RNG per sample.
        flow: schedule settings.
        target_geometry, source_geometry: per-token camera features (see :class:`DiT`).
        return_x0: also return the clean estimate ``x0 = x_σ − σ·v`` the prediction implies
            (with gradients) and the σ of every sample, for a loss on the decoded signal.
        weighting: ``"velocity"`` (the velocity MSE) or ``"x0"`` (the MSE of the clean estimate,
            every σ alike; :data:`FLOW_LOSS_WEIGHTINGS`).

    Returns:
        The scalar mean squared error (float32); with ``return_x0``, ``(loss, x0_hat, sigma)``.

    Shapes:
        x0 ``[B, S_tgt, P, C]``, sources ``L x [B, S_src, P_src, C_tap]``, pose12 ``[B, S_tgt, 12]``.
    """
    B, S, P, C = x0.shape
    if weighting not in FLOW_LOSS_WEIGHTINGS:
        raise ValueError(f"weighting: expected one of {FLOW_LOSS_WEIGHTINGS}, got {weighting!r}")
    if len(generators) != B:
        raise ValueError(f"flow_matching_loss: {len(generators)} generators for a batch of {B}")
    shift = flow.resolve_shift(num_views=S, num_tokens=P, dim=C)
    sigma = torch.cat(
        [sample_training_sigmas(1, shift=shift, config=flow, generator=g) for g in generators]
    ).to(x0.device)  # [B]
    noise = torch.stack([torch.randn(S, P, C, generator=g) for g in generators]).to(x0.device)
    x_t = add_noise(x0, noise, sigma)
    velocity = denoiser(
        x_t, sigma, pose12, grid=grid, sources=sources,
        target_geometry=target_geometry, source_geometry=source_geometry,
    )  # fmt: skip
    x0_hat = x0_from_velocity(x_t, velocity.float(), sigma) if return_x0 or weighting == "x0" else None
    if weighting == "x0":
        loss = torch.mean((x0_hat - x0.float()) ** 2)
    else:
        loss = torch.mean((velocity.float() - velocity_target(x0, noise)) ** 2)
    if not return_x0:
        return loss
    return loss, x0_hat, sigma  # x0_hat [B, S, P, C], sigma [B]
