"""Sampling target tokens with diffusers' ``FlowMatchEulerDiscreteScheduler`` (paper §3.3).

Two σ grids (DECISIONS §6, DIFFUSION.md §1.10):

* ``single_shift`` (default): the grid ``shift(linspace(1, 1/T, N))`` is computed here
  (:func:`z3d.diffusion.schedules.inference_sigmas`) and handed to a scheduler built with
  ``shift=1`` via ``set_timesteps(sigmas=...)``, so the shift is applied exactly once no
  matter how a diffusers version treats custom sigmas (it is checked after the call).
* ``diffusers_default``: ``FlowMatchEulerDiscreteScheduler(shift=α).set_timesteps(N)``,
  the library's behaviour, which in 0.43 shifts the clean end twice (issue 13243).

The denoiser's cross-attention keys/values are projected once per sample
(:meth:`DiT.precompute_context`) and reused in every step unless ``use_cache=False``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch

from z3d.diffusion.schedules import FlowMatchingConfig, InferenceSchedule, inference_sigmas
from z3d.utils.shapes import check_shapes

if TYPE_CHECKING:
    from diffusers import FlowMatchEulerDiscreteScheduler

    from z3d.diffusion.dit import DiT

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def make_scheduler(
    *,
    shift: float,
    num_steps: int,
    schedule: InferenceSchedule = "single_shift",
    num_train_timesteps: int = 1000,
    device: torch.device | str | None = None,
) -> FlowMatchEulerDiscreteScheduler:
    """A diffusers scheduler with its inference grid set for one sampling run.

    Args:
        shift: α of the diffused tensor.
        num_steps: number of Euler steps.
        schedule: ``"single_shift"`` or ``"diffusers_default"`` (see the module docstring).
        num_train_timesteps: diffusers' training-grid size ``T``.
        device: where the scheduler keeps its grid.

    Returns:
        The scheduler; ``timesteps`` (``1000·σ``, length N) and ``sigmas`` (length N+1) are set.
    """
    from diffusers import FlowMatchEulerDiscreteScheduler  # heavy import, deferred to use

    if schedule == "single_shift":
        sigmas = inference_sigmas(
            num_steps, shift=shift, schedule=schedule, num_train_timesteps=num_train_timesteps
        )
        # shift=1 makes the scheduler's own shift the identity: ours is the only one applied.
        scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=num_train_timesteps, shift=1.0)
        scheduler.set_timesteps(sigmas=sigmas[:-1].numpy(), device=device)
        if not torch.allclose(scheduler.sigmas.cpu(), sigmas, atol=1e-6, rtol=0):
            raise RuntimeError("make_scheduler: diffusers changed the explicit single-shift sigma grid")
    elif schedule == "diffusers_default":
        scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=num_train_timesteps, shift=shift)
        scheduler.set_timesteps(num_steps, device=device)
    else:
        raise ValueError(f"make_scheduler: unknown schedule {schedule!r}")
    return scheduler


def sample_flow(
    velocity_fn: VelocityFn,
    noise: torch.Tensor,
    *,
    shift: float,
    num_steps: int = 50,
    schedule: InferenceSchedule = "single_shift",
    num_train_timesteps: int = 1000,
) -> torch.Tensor:
    """Integrate the flow ODE from pure noise (σ = 1) to σ = 0 with diffusers' Euler steps.

    Args:
        velocity_fn: ``(x_σ, σ [B]) -> v̂``, a ``"flow_velocity"`` (``ε − x0``) prediction.
        noise: the starting sample ``x_1 = ε``.
        shift: α.
        num_steps: Euler steps.
        schedule: the σ grid.
        num_train_timesteps: diffusers' training-grid size.

    Returns:
        The sample at σ = 0, float32.

    Shapes:
        noise ``[B, ...]`` -> ``[B, ...]``.
    """
    scheduler = make_scheduler(
        shift=shift,
        num_steps=num_steps,
        schedule=schedule,
        num_train_timesteps=num_train_timesteps,
        device=noise.device,
    )
    x = noise.float()  # the latent stays fp32 even when the denoiser runs in bf16
    batch = x.shape[0]
    for step_idx, timestep in enumerate(scheduler.timesteps):
        sigma = scheduler.sigmas[step_idx].to(x.device).expand(batch)  # (B,)
        velocity = velocity_fn(x, sigma).float()
        x = scheduler.step(velocity, timestep, x, return_dict=False)[0]
    return x


@torch.no_grad()
def sample_tokens(
    denoiser: DiT,
    *,
    sources: Sequence[torch.Tensor],
    pose12: torch.Tensor,
    grid: tuple[int, int],
    config: FlowMatchingConfig,
    source_grid: tuple[int, int] | None = None,
    noise: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    num_steps: int | None = None,
    use_cache: bool = True,
    target_geometry: torch.Tensor | None = None,
    source_geometry: torch.Tensor | None = None,
) -> torch.Tensor:
    """Sample (standardised) target tokens conditioned on the sources and the target poses.

    α is recomputed from the tensor diffused here (#targets x P x C), unless the config
    fixes it. Undo the token standardisation before decoding.

    Args:
        denoiser: the Z3D DiT.
        sources: the clean source tokens of every tap.
        pose12: relative pose of each target view to source 0.
        grid: the target patch grid ``(h, w)``.
        config: flow-matching settings (schedule, steps, shift rule).
        source_grid: the source patch grid (default ``grid``).
        noise: the starting noise ``ε``; drawn from ``generator`` when ``None``.
        generator: RNG for the noise.
        num_steps: overrides ``config.num_inference_steps``.
        use_cache: project the cross-attention keys/values once instead of every step.
        target_geometry, source_geometry: per-token camera features (see :class:`DiT`).

    Returns:
        The sampled target tokens, float32.

    Shapes:
        sources ``L x [B, S_src, P_src, C_tap]``, pose12 ``[B, S_tgt, 12]`` -> ``[B, S_tgt, P, C]``.
    """
    batch, num_views = pose12.shape[:2]
    num_tokens, dim = grid[0] * grid[1], denoiser.config.in_dim
    if noise is None:
        noise = torch.randn(batch, num_views, num_tokens, dim, generator=generator, device=pose12.device)
    check_shapes(noise=(noise, f"{batch} {num_views} {num_tokens} {dim}"))
    shift = config.resolve_shift(num_views=num_views, num_tokens=num_tokens, dim=dim)
    source_grid = tuple(grid) if source_grid is None else source_grid
    context = (
        denoiser.precompute_context(sources, source_grid=source_grid, source_geometry=source_geometry)
        if use_cache
        else None
    )

    def velocity_fn(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        if context is not None:
            return denoiser(x, sigma, pose12, grid=grid, context=context, target_geometry=target_geometry)
        return denoiser(
            x, sigma, pose12, grid=grid, sources=sources, source_grid=source_grid,
            target_geometry=target_geometry, source_geometry=source_geometry,
        )  # fmt: skip

    return sample_flow(
        velocity_fn,
        noise,
        shift=shift,
        num_steps=config.num_inference_steps if num_steps is None else num_steps,
        schedule=config.inference_schedule,
        num_train_timesteps=config.num_train_timesteps,
    )
