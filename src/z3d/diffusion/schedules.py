"""Flow matching for Z3D: the noising path, the shift, training times and the Euler step.

Rectified flow (SD3; DECISIONS §6–7; DIFFUSION.md §0):

* path ``x_σ = (1 − σ)·x0 + σ·ε``, σ = 1 is pure noise, σ = 0 clean;
* prediction target ``v = ε − x0`` (``"flow_velocity"``), so ``x0 = x_σ − σ·v``;
* shift ``σ' = α·σ / (1 + (α − 1)·σ)`` with the dimension-dependent ``α = sqrt(m / 4096)``,
  ``m`` = (#target views)·P·C of the tensor diffused (RAE; paper supplement §2);
* training σ: logit-normal(0, 1) (or uniform), then shifted, continuous;
* sampling: 50 Euler steps ``x ← x + (σ_next − σ)·v̂`` over a shifted grid ending in 0.

All functions are stateless; :mod:`z3d.diffusion.sampling` drives diffusers' scheduler.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

PredictionTarget = Literal["flow_velocity"]
InferenceSchedule = Literal["single_shift", "diffusers_default"]
TrainSigmaSampling = Literal["logit_normal", "uniform"]


@dataclass(frozen=True, kw_only=True)
class FlowMatchingConfig:
    """Flow-matching training and sampling settings.

    Attributes:
        prediction_target: what the denoiser predicts; only ``"flow_velocity"`` (``ε − x0``).
        train_sigma_sampling: density of the training σ before the shift.
        logit_mean: mean of the logit-normal density.
        logit_std: standard deviation of the logit-normal density.
        train_sigma_one_fraction: the share of training samples whose σ is exactly 1 (pure
            noise), drawn after the density: there the clean estimate is the conditional mean,
            what the sampler's first step returns. 0 (the paper's) draws nothing more; 1 makes
            the denoiser a regressor of the conditional mean (not a generative model).
        shift_base_dim: the reference dimension ``n`` of ``α = sqrt(m / n)``.
        shift: a fixed α; ``None`` derives it from the diffused tensor (``dimension_shift``).
        inference_schedule: ``"single_shift"`` (the shift applied once, RAE's grid) or
            ``"diffusers_default"`` (``FlowMatchEulerDiscreteScheduler(shift=α).set_timesteps(N)``,
            which shifts the clean end twice; diffusers issue 13243).
        num_inference_steps: Euler steps at sampling time.
        num_train_timesteps: diffusers' training-grid size; the last non-zero inference σ
            is ``shift(1 / num_train_timesteps)``.
    """

    prediction_target: PredictionTarget = "flow_velocity"
    train_sigma_sampling: TrainSigmaSampling = "logit_normal"
    logit_mean: float = 0.0
    logit_std: float = 1.0
    train_sigma_one_fraction: float = 0.0
    shift_base_dim: int = 4096
    shift: float | None = None
    inference_schedule: InferenceSchedule = "single_shift"
    num_inference_steps: int = 50
    num_train_timesteps: int = 1000

    def __post_init__(self) -> None:
        if self.prediction_target != "flow_velocity":
            raise ValueError(f"FlowMatchingConfig.prediction_target: unknown {self.prediction_target!r}")
        if self.train_sigma_sampling not in ("logit_normal", "uniform"):
            raise ValueError(
                f"FlowMatchingConfig.train_sigma_sampling: unknown {self.train_sigma_sampling!r}"
            )
        if self.inference_schedule not in ("single_shift", "diffusers_default"):
            raise ValueError(f"FlowMatchingConfig.inference_schedule: unknown {self.inference_schedule!r}")
        if not self.logit_std > 0:
            raise ValueError(f"FlowMatchingConfig.logit_std must be > 0, got {self.logit_std}")
        if not 0.0 <= self.train_sigma_one_fraction <= 1.0:
            raise ValueError(
                f"FlowMatchingConfig.train_sigma_one_fraction must be in [0, 1], got {self.train_sigma_one_fraction}"
            )
        if self.shift is not None and not self.shift > 0:
            raise ValueError(f"FlowMatchingConfig.shift must be > 0, got {self.shift}")
        for name in ("shift_base_dim", "num_inference_steps", "num_train_timesteps"):
            if getattr(self, name) < 1:
                raise ValueError(f"FlowMatchingConfig.{name} must be >= 1, got {getattr(self, name)}")

    def resolve_shift(self, *, num_views: int, num_tokens: int, dim: int) -> float:
        """α for a diffused tensor of ``num_views x num_tokens x dim`` (or the fixed ``shift``)."""
        if self.shift is not None:
            return self.shift
        return dimension_shift(num_views, num_tokens, dim, base_dim=self.shift_base_dim)


def dimension_shift(num_views: int, num_tokens: int, dim: int, *, base_dim: int = 4096) -> float:
    """The dimension-dependent shift ``α = sqrt(m / n)``, ``m = num_views·num_tokens·dim``.

    VGGT-1B: 1 target view x 1369 tokens x 2048 channels gives α = 26.163; 4 targets 52.326.
    """
    for name, value in (
        ("num_views", num_views),
        ("num_tokens", num_tokens),
        ("dim", dim),
        ("base_dim", base_dim),
    ):
        if value < 1:
            raise ValueError(f"dimension_shift: {name} must be >= 1, got {value}")
    return math.sqrt(num_views * num_tokens * dim / base_dim)


def shift_sigmas(sigma: torch.Tensor, shift: float) -> torch.Tensor:
    """SD3's time shift ``α·σ / (1 + (α − 1)·σ)``: fixes 0 and 1, divides the SNR by α².

    Shapes:
        sigma ``[...]`` -> ``[...]``.
    """
    return shift * sigma / (1 + (shift - 1) * sigma)


def add_noise(x0: torch.Tensor, noise: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """The flow path ``x_σ = (1 − σ)·x0 + σ·ε``, one σ per sample.

    Shapes:
        x0, noise ``[B, ...]``, sigma ``[B]`` -> ``[B, ...]``.
    """
    sigma = sigma.reshape(-1, *([1] * (x0.dim() - 1))).to(x0.dtype)
    return (1 - sigma) * x0 + sigma * noise


def velocity_target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The ``"flow_velocity"`` target ``v = ε − x0`` (= d x_σ / dσ)."""
    return noise - x0


def x0_from_velocity(x_t: torch.Tensor, velocity: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """The clean estimate ``x0 = x_σ − σ·v`` implied by a velocity prediction.

    Shapes:
        x_t, velocity ``[B, ...]``, sigma ``[B]`` or scalar -> ``[B, ...]``.
    """
    if sigma.dim() == 1:
        sigma = sigma.reshape(-1, *([1] * (x_t.dim() - 1)))
    return x_t - sigma.to(x_t.dtype) * velocity


def velocity_from_x0(x_t: torch.Tensor, x0: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """The velocity ``v = (x_σ − x0) / σ`` whose clean estimate is ``x0`` (:func:`x0_from_velocity`'s inverse).

    Shapes:
        x_t, x0 ``[B, ...]``, sigma ``[B]`` (positive) -> ``[B, ...]``.
    """
    sigma = sigma.reshape(-1, *([1] * (x_t.dim() - 1))).to(x_t.dtype)
    return (x_t - x0) / sigma


def sample_training_sigmas(
    batch_size: int,
    *,
    shift: float,
    config: FlowMatchingConfig,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Continuous training noise levels: logit-normal (or uniform) σ, then shifted by α.

    Args:
        batch_size: number of samples ``B``; each gets one σ (shared by its target views).
        shift: α of the diffused tensor.
        config: the density settings.
        generator: RNG (passed in, never global).
        device: where to put the result.

    Returns:
        σ in [0, 1], float32.

    Shapes:
        -> ``[B]``.
    """
    if config.train_sigma_sampling == "logit_normal":
        normal = torch.randn(batch_size, generator=generator, device=device)
        sigma = torch.sigmoid(config.logit_mean + config.logit_std * normal)
    else:
        sigma = torch.rand(batch_size, generator=generator, device=device)
    sigma = shift_sigmas(sigma, shift)
    if config.train_sigma_one_fraction > 0:
        at_one = torch.rand(batch_size, generator=generator, device=device) < config.train_sigma_one_fraction
        sigma = sigma.masked_fill(at_one, 1.0)
    return sigma


def inference_sigmas(
    num_steps: int,
    *,
    shift: float,
    schedule: InferenceSchedule = "single_shift",
    num_train_timesteps: int = 1000,
) -> torch.Tensor:
    """The σ grid of a sampling run, closed form, terminal 0 appended (diffusers' layout).

    ``single_shift``: ``shift(linspace(1, 1/T, N))``, the grid RAE samples on (last σ 0.0255
    for α = 26.16). ``diffusers_default``: ``shift(linspace(1, shift(1/T), N))``, what
    ``FlowMatchEulerDiscreteScheduler(shift=α).set_timesteps(N)`` builds in diffusers 0.43,
    because its ``sigma_min`` is already shifted (last σ 0.4066 for α = 26.16).

    Args:
        num_steps: number of Euler steps ``N``.
        shift: α.
        schedule: which grid.
        num_train_timesteps: ``T``; the unshifted grid ends at ``1/T``.

    Returns:
        Descending σ, float32.

    Shapes:
        -> ``[N + 1]``.
    """
    if num_steps < 1:
        raise ValueError(f"inference_sigmas: num_steps must be >= 1, got {num_steps}")
    sigma_min = torch.tensor(1.0 / num_train_timesteps, dtype=torch.float64)
    if schedule == "diffusers_default":
        sigma_min = shift_sigmas(sigma_min, shift)
    elif schedule != "single_shift":
        raise ValueError(f"inference_sigmas: unknown schedule {schedule!r}")
    grid = shift_sigmas(torch.linspace(1.0, float(sigma_min), num_steps, dtype=torch.float64), shift)
    return torch.cat([grid, grid.new_zeros(1)]).float()  # (N + 1,)


def euler_step(
    x: torch.Tensor, velocity: torch.Tensor, sigma: float | torch.Tensor, sigma_next: float | torch.Tensor
) -> torch.Tensor:
    """One Euler step of the flow ODE: ``x + (σ_next − σ)·v``.

    Expects the ``"flow_velocity"`` target ``v ≈ ε − x0``; with σ_next < σ it moves toward
    the data. Pure: no scheduler state.

    Shapes:
        x, velocity ``[B, ...]``; sigma, sigma_next scalars or ``[B]`` -> ``[B, ...]``.
    """
    sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device)
    sigma_next = torch.as_tensor(sigma_next, dtype=x.dtype, device=x.device)
    dt = sigma_next - sigma
    if dt.dim() == 1:
        dt = dt.reshape(-1, *([1] * (x.dim() - 1)))
    return x + dt * velocity
