"""Sampling target tokens with diffusers' flow-matching schedulers (paper §3.3).

Solvers (:data:`SOLVERS`, chosen by name), each a diffusers scheduler driven by one loop
(:func:`sample_flow`) around a single ``denoise(x_σ, σ) -> v̂`` callable:

* ``euler``: ``FlowMatchEulerDiscreteScheduler``, 1 denoiser evaluation (NFE) per step;
* ``heun``: ``FlowMatchHeunDiscreteScheduler``, 2 per step, except the last step to σ = 0,
  which is an Euler step (Heun's corrector would divide by σ = 0): ``2N − 1`` for N steps;
* ``unipc``: ``UniPCMultistepScheduler`` configured for flow matching
  (``use_flow_sigmas=True``, ``prediction_type="flow_prediction"``, order 2, bh2), 1 per step:
  its corrector reuses the next step's evaluation.

Two σ grids (DECISIONS §6, DIFFUSION.md §1.10), the same for every solver:

* ``single_shift`` (default): ``shift(linspace(1, 1/T, N))`` and a terminal 0, computed here
  (:func:`z3d.diffusion.schedules.inference_sigmas`) and handed to a scheduler whose own shift
  is the identity, so the shift is applied exactly once;
* ``diffusers_default``: what ``FlowMatchEulerDiscreteScheduler(shift=α).set_timesteps(N)``
  builds in diffusers 0.43, which shifts the clean end twice (issue 13243).

How each scheduler gets the grid: Euler and UniPC take it as ``set_timesteps(sigmas=...)``
(UniPC nudges σ = 1 to 1 − 1e-6 so its log-SNR stays finite). Heun's ``set_timesteps`` takes
no sigmas in 0.43, so the grid is written into its ``sigmas`` / ``timesteps`` in the layout
its ``set_timesteps`` produces (every interior σ twice). Every scheduler's grid is checked
against :func:`inference_sigmas` after it is set, so a diffusers version that shifts again
fails loudly instead of sampling on another grid.

The denoiser's cross-attention keys/values are projected once per sample
(:meth:`DiT.precompute_context`) and reused in every evaluation unless ``use_cache=False``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import torch

from z3d.diffusion.schedules import FlowMatchingConfig, InferenceSchedule, inference_sigmas
from z3d.utils.shapes import check_shapes

if TYPE_CHECKING:
    from z3d.diffusion.dit import DiT

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Solver = Literal["euler", "heun", "unipc"]
_GRID_ATOL = 1e-5  # UniPC's 1 − 1e-6 nudge of σ = 1, plus float32 rounding


@dataclass(frozen=True, kw_only=True)
class SolverSpec:
    """One solver: the diffusers scheduler it drives and its cost in denoiser evaluations.

    Attributes:
        name: the registry name.
        scheduler: the diffusers class name.
        order: the solver's order of accuracy.
        evals_per_step: denoiser evaluations of an interior step.
        description: one line for ``--help`` and the docs.
    """

    name: str
    scheduler: str
    order: int
    evals_per_step: int
    description: str

    def nfe(self, num_steps: int) -> int:
        """Denoiser evaluations of a run of ``num_steps`` steps (Heun's last step is Euler)."""
        if num_steps < 1:
            raise ValueError(f"{self.name}: num_steps must be >= 1, got {num_steps}")
        return self.evals_per_step * (num_steps - 1) + 1


SOLVERS: dict[str, SolverSpec] = {
    "euler": SolverSpec(
        name="euler", scheduler="FlowMatchEulerDiscreteScheduler", order=1, evals_per_step=1,
        description="first order, 1 evaluation per step (the paper's sampler)",
    ),
    "heun": SolverSpec(
        name="heun", scheduler="FlowMatchHeunDiscreteScheduler", order=2, evals_per_step=2,
        description="second order, 2 evaluations per step (2N - 1 for N steps)",
    ),
    "unipc": SolverSpec(
        name="unipc", scheduler="UniPCMultistepScheduler", order=2, evals_per_step=1,
        description="multistep predictor-corrector (UniPC bh2, order 2), 1 evaluation per step",
    ),
}  # fmt: skip
SOLVER_NAMES: tuple[str, ...] = tuple(SOLVERS)


def get_solver(solver: str) -> SolverSpec:
    """The :class:`SolverSpec` of ``solver``; a ``ValueError`` names the known ones."""
    try:
        return SOLVERS[solver]
    except KeyError:
        raise ValueError(f"solver: unknown {solver!r} (known: {', '.join(SOLVER_NAMES)})") from None


def solver_nfe(solver: str, num_steps: int) -> int:
    """Denoiser evaluations (NFE) of ``num_steps`` steps of ``solver``."""
    return get_solver(solver).nfe(num_steps)


def steps_for_nfe(solver: str, nfe: int) -> int:
    """The most steps of ``solver`` whose NFE is at most ``nfe`` (at least 1 step)."""
    if nfe < 1:
        raise ValueError(f"steps_for_nfe: nfe must be >= 1, got {nfe}")
    spec = get_solver(solver)
    return max(1, (nfe - 1) // spec.evals_per_step + 1)


def make_scheduler(
    *,
    shift: float,
    num_steps: int,
    schedule: InferenceSchedule = "single_shift",
    solver: Solver = "euler",
    num_train_timesteps: int = 1000,
    device: torch.device | str | None = None,
) -> Any:
    """A diffusers scheduler of ``solver`` with its inference grid set for one sampling run.

    Args:
        shift: α of the diffused tensor.
        num_steps: number of solver steps ``N`` (not evaluations: see :func:`solver_nfe`).
        schedule: ``"single_shift"`` or ``"diffusers_default"`` (see the module docstring).
        solver: a name of :data:`SOLVERS`.
        num_train_timesteps: diffusers' training-grid size ``T``.
        device: where the scheduler keeps its grid.

    Returns:
        The scheduler, begin index 0; :func:`scheduler_grid` of it equals
        ``inference_sigmas(num_steps, shift=shift, schedule=schedule)``.

    Raises:
        ValueError: an unknown solver or schedule.
        RuntimeError: the scheduler's grid differs from the project's (a diffusers change).
    """
    import diffusers  # heavy import, deferred to use

    spec = get_solver(solver)
    if schedule not in ("single_shift", "diffusers_default"):
        raise ValueError(f"make_scheduler: unknown schedule {schedule!r}")
    grid = inference_sigmas(
        num_steps, shift=shift, schedule=schedule, num_train_timesteps=num_train_timesteps
    )
    T = num_train_timesteps
    if spec.name == "euler" and schedule == "diffusers_default":
        scheduler = diffusers.FlowMatchEulerDiscreteScheduler(num_train_timesteps=T, shift=shift)
        scheduler.set_timesteps(num_steps, device=device)  # the library's own (double-shifted) grid
    elif spec.name == "euler":
        # shift=1 makes the scheduler's own shift the identity: ours is the only one applied.
        scheduler = diffusers.FlowMatchEulerDiscreteScheduler(num_train_timesteps=T, shift=1.0)
        scheduler.set_timesteps(sigmas=grid[:-1].numpy(), device=device)
    elif spec.name == "heun":
        scheduler = diffusers.FlowMatchHeunDiscreteScheduler(num_train_timesteps=T, shift=1.0)
        scheduler.set_timesteps(num_steps, device=device)  # resets its state; the grid is replaced
        sig = grid.to(device)
        interior = sig[1:-1].repeat_interleave(2)  # each interior σ ends one step and starts the next
        scheduler.sigmas = torch.cat([sig[:1], interior, sig[-1:]])  # (2N,)
        scheduler.timesteps = T * torch.cat([sig[:1], interior])  # (2N - 1,): one per evaluation
    else:
        scheduler = diffusers.UniPCMultistepScheduler(
            num_train_timesteps=T, use_flow_sigmas=True, prediction_type="flow_prediction",
            flow_shift=1.0, solver_order=2, solver_type="bh2", predict_x0=True,
            final_sigmas_type="zero",
        )  # fmt: skip
        scheduler.set_timesteps(sigmas=grid[:-1].numpy(), device=device)
    scheduler.set_begin_index(0)  # no timestep lookup: UniPC's integer timesteps can repeat near σ = 1
    if not torch.allclose(scheduler_grid(scheduler, solver).cpu(), grid, atol=_GRID_ATOL, rtol=0):
        raise RuntimeError(f"make_scheduler: diffusers' {spec.scheduler} changed the {schedule} σ grid")
    return scheduler


def scheduler_grid(scheduler: Any, solver: Solver) -> torch.Tensor:
    """The distinct σ grid a scheduler of ``solver`` steps through (terminal 0 included).

    Shapes:
        -> ``[N + 1]``.
    """
    if get_solver(solver).name == "heun":
        return torch.cat([scheduler.sigmas[:1], scheduler.sigmas[1::2]])  # undo the repeats
    return scheduler.sigmas


def sample_flow(
    velocity_fn: VelocityFn,
    noise: torch.Tensor,
    *,
    shift: float,
    num_steps: int = 50,
    schedule: InferenceSchedule = "single_shift",
    solver: Solver = "euler",
    num_train_timesteps: int = 1000,
    return_first_estimate: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Integrate the flow ODE from pure noise (σ = 1) to σ = 0 with a diffusers solver.

    The only model call is ``velocity_fn``, :func:`solver_nfe` times, each at the σ the
    scheduler is at (the start of a step, or Heun's end-of-step corrector point).
    Every solver's first evaluation is at σ = 1 on the noise itself, where the clean estimate
    ``x̂0 = x_1 − v̂`` is the denoiser's conditional mean ``E[x0 | conditioning]`` (the flow
    objective's minimiser there does not depend on ε); ``return_first_estimate`` returns it
    beside the sample at no extra cost (one Euler step's sample is the same tensor).

    Args:
        velocity_fn: ``(x_σ, σ [B]) -> v̂``, a ``"flow_velocity"`` (``ε − x0``) prediction.
        noise: the starting sample ``x_1 = ε``.
        shift: α.
        num_steps: solver steps.
        schedule: the σ grid.
        solver: a name of :data:`SOLVERS`.
        num_train_timesteps: diffusers' training-grid size.
        return_first_estimate: also return the clean estimate of the first evaluation.

    Returns:
        The sample at σ = 0, float32; with ``return_first_estimate``, ``(sample, x̂0 at σ = 1)``.

    Shapes:
        noise ``[B, ...]`` -> ``[B, ...]`` (each of the pair).
    """
    scheduler = make_scheduler(
        shift=shift,
        num_steps=num_steps,
        schedule=schedule,
        solver=solver,
        num_train_timesteps=num_train_timesteps,
        device=noise.device,
    )
    x = noise.float()  # the latent stays fp32 even when the denoiser runs in bf16
    batch = x.shape[0]
    first_estimate = None
    for timestep in scheduler.timesteps:
        step_idx = scheduler.step_index or 0  # None before the first step
        sigma = scheduler.sigmas[step_idx].to(x.device).expand(batch)  # (B,)
        velocity = velocity_fn(x, sigma).float()
        if first_estimate is None:
            first_estimate = x - sigma.view(-1, *([1] * (x.ndim - 1))) * velocity  # σ = 1: x_1 − v̂
        x = scheduler.step(velocity, timestep, x, return_dict=False)[0]
    return (x, first_estimate) if return_first_estimate else x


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
    solver: Solver = "euler",
    use_cache: bool = True,
    target_geometry: torch.Tensor | None = None,
    source_geometry: torch.Tensor | None = None,
    return_first_estimate: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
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
        num_steps: solver steps; overrides ``config.num_inference_steps``.
        solver: a name of :data:`SOLVERS` (NFE: :func:`solver_nfe`).
        use_cache: project the cross-attention keys/values once instead of every step.
        target_geometry, source_geometry: per-token camera features (see :class:`DiT`).
        return_first_estimate: also return the denoiser's conditional mean (its clean estimate
            at σ = 1, :func:`sample_flow`).

    Returns:
        The sampled target tokens, float32; with ``return_first_estimate``, ``(sample, mean)``.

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
        solver=solver,
        num_train_timesteps=config.num_train_timesteps,
        return_first_estimate=return_first_estimate,
    )
