"""Sampling with diffusers' FlowMatchEulerDiscreteScheduler: grids, the double shift, x0 recovery."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from z3d.diffusion.dit import DiT, dit_tiny
from z3d.diffusion.sampling import make_scheduler, sample_flow, sample_tokens
from z3d.diffusion.schedules import FlowMatchingConfig, dimension_shift, euler_step, inference_sigmas

diffusers = pytest.importorskip("diffusers")

ALPHA_1 = dimension_shift(1, 1369, 2048)  # 26.163
ALPHA_4 = dimension_shift(4, 1369, 2048)  # 52.326


@pytest.mark.parametrize("alpha", [1.0, ALPHA_1, ALPHA_4])
def test_single_shift_grid_is_the_documented_recipe(alpha: float) -> None:
    ours = make_scheduler(shift=alpha, num_steps=50, schedule="single_shift")
    # DIFFUSION.md: a scheduler with shift=α shifts explicit sigmas exactly once.
    recipe = diffusers.FlowMatchEulerDiscreteScheduler(shift=alpha)
    recipe.set_timesteps(sigmas=np.linspace(1.0, 0.001, 50))
    assert torch.allclose(ours.sigmas, recipe.sigmas, atol=1e-6)
    assert torch.allclose(ours.sigmas, inference_sigmas(50, shift=alpha, schedule="single_shift"), atol=1e-6)
    assert torch.allclose(ours.timesteps, 1000 * ours.sigmas[:-1], atol=1e-3)
    assert len(ours.timesteps) == 50 and len(ours.sigmas) == 51


@pytest.mark.parametrize(("alpha", "last_sigma"), [(ALPHA_1, 0.4066), (ALPHA_4, 0.7327)])
def test_diffusers_default_shifts_twice(alpha: float, last_sigma: float) -> None:
    """diffusers 0.43 (issue 13243): ``set_timesteps(N)`` re-shifts an already shifted sigma_min."""
    library = diffusers.FlowMatchEulerDiscreteScheduler(shift=alpha)
    library.set_timesteps(50)
    ours = make_scheduler(shift=alpha, num_steps=50, schedule="diffusers_default")
    assert torch.equal(ours.sigmas, library.sigmas)
    closed_form = inference_sigmas(50, shift=alpha, schedule="diffusers_default")
    assert torch.allclose(library.sigmas, closed_form, atol=1e-6)
    single = inference_sigmas(50, shift=alpha, schedule="single_shift")
    assert (library.sigmas - single).abs().max() > 0.3  # the default grid is not the single shift
    assert float(library.sigmas[-2]) == pytest.approx(last_sigma, abs=1e-3)
    assert float(single[-2]) < 0.06


def test_schedules_agree_without_shift() -> None:
    a = make_scheduler(shift=1.0, num_steps=20, schedule="single_shift")
    b = make_scheduler(shift=1.0, num_steps=20, schedule="diffusers_default")
    assert torch.allclose(a.sigmas, b.sigmas, atol=1e-6)


@pytest.mark.parametrize("schedule", ["single_shift", "diffusers_default"])
def test_exact_velocity_recovers_x0(schedule: str) -> None:
    gen = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(2, 3, 6, 8, generator=gen), torch.randn(2, 3, 6, 8, generator=gen)
    calls = []

    def exact_velocity(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        calls.append(sigma.clone())
        return noise - x0

    out = sample_flow(exact_velocity, noise, shift=ALPHA_1, num_steps=50, schedule=schedule)
    assert (out - x0).abs().max() < 1e-5
    assert len(calls) == 50 and calls[0].shape == (2,) and float(calls[0][0]) == 1.0


def test_scheduler_step_equals_pure_euler_step() -> None:
    gen = torch.Generator().manual_seed(1)
    noise = torch.randn(2, 4, 8, generator=gen)
    weight = torch.randn(8, 8, generator=gen) * 0.3

    def velocity(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:  # a non-trivial field
        return torch.tanh(x @ weight) * (1 + sigma[:, None, None])

    out = sample_flow(velocity, noise, shift=3.0, num_steps=7)
    sigmas = inference_sigmas(7, shift=3.0)
    x = noise
    for sigma, sigma_next in zip(sigmas[:-1], sigmas[1:], strict=True):
        x = euler_step(x, velocity(x, sigma.expand(2)), sigma, sigma_next)
    assert torch.allclose(out, x, atol=1e-5)


def _model_and_inputs(num_tgt: int = 3, num_src: int = 2, grid: tuple[int, int] = (2, 3)):
    model = DiT(dit_tiny(16, tap_dim=12))
    gen = torch.Generator().manual_seed(2)
    sources = [torch.randn(1, num_src, grid[0] * grid[1], 12, generator=gen) for _ in range(4)]
    pose12 = torch.randn(1, num_tgt, 12, generator=gen)
    return model, sources, pose12, grid


def test_sample_tokens_zero_init_returns_the_noise() -> None:
    model, sources, pose12, grid = _model_and_inputs()
    noise = torch.randn(1, 3, 6, 16)
    out = sample_tokens(
        model,
        sources=sources,
        pose12=pose12,
        grid=grid,
        config=FlowMatchingConfig(num_inference_steps=5),
        noise=noise,
    )
    assert torch.equal(out, noise)  # velocity is exactly 0 at init: every Euler step is the identity


def test_sample_tokens_cache_on_off_identical() -> None:
    model, sources, pose12, grid = _model_and_inputs(num_tgt=4)
    with torch.no_grad():
        for param in model.parameters():
            param.normal_(0, 0.2)
    config = FlowMatchingConfig(num_inference_steps=4)
    kwargs = dict(sources=sources, pose12=pose12, grid=grid, config=config)
    cached = sample_tokens(model, **kwargs, generator=torch.Generator().manual_seed(5), use_cache=True)
    uncached = sample_tokens(model, **kwargs, generator=torch.Generator().manual_seed(5), use_cache=False)
    assert cached.shape == (1, 4, 6, 16)
    assert torch.allclose(cached, uncached, atol=1e-6, rtol=0)
    noise = torch.randn(1, 4, 6, 16, generator=torch.Generator().manual_seed(5))
    assert not torch.allclose(cached, noise, atol=1e-3)  # the trained-looking model did move x
    with pytest.raises(ValueError, match="noise"):
        sample_tokens(model, **kwargs, noise=torch.randn(1, 4, 6, 15))


# -- solvers ---------------------------------------------------------------------------------
from z3d.diffusion.sampling import (  # noqa: E402
    SOLVER_NAMES,
    SOLVERS,
    get_solver,
    scheduler_grid,
    solver_nfe,
    steps_for_nfe,
)


def test_solver_registry_names_and_schedulers() -> None:
    assert SOLVER_NAMES == ("euler", "heun", "unipc")
    for name, spec in SOLVERS.items():
        assert spec.name == name and hasattr(diffusers, spec.scheduler)
    with pytest.raises(ValueError, match="known: euler, heun, unipc"):
        get_solver("dpm")
    with pytest.raises(ValueError, match="solver"):
        make_scheduler(shift=2.0, num_steps=4, solver="rk4")


@pytest.mark.parametrize(
    ("solver", "steps", "nfe"),
    [("euler", 1, 1), ("euler", 50, 50), ("heun", 1, 1), ("heun", 2, 3), ("heun", 25, 49), ("unipc", 8, 8)],
)
def test_nfe_accounting(solver: str, steps: int, nfe: int) -> None:
    assert solver_nfe(solver, steps) == nfe
    calls = []

    def velocity(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        calls.append(sigma)
        return torch.zeros_like(x)

    sample_flow(velocity, torch.randn(1, 4), shift=ALPHA_1, num_steps=steps, solver=solver)
    assert len(calls) == nfe  # the count the tables report is the count the model sees


@pytest.mark.parametrize(("solver", "nfe", "steps"), [("euler", 16, 16), ("heun", 16, 8), ("heun", 2, 1),
                                                      ("heun", 50, 25), ("unipc", 4, 4)])  # fmt: skip
def test_steps_for_nfe_stays_within_the_budget(solver: str, nfe: int, steps: int) -> None:
    assert steps_for_nfe(solver, nfe) == steps
    assert solver_nfe(solver, steps) <= nfe < solver_nfe(solver, steps + 1)


@pytest.mark.parametrize("solver", SOLVER_NAMES)
@pytest.mark.parametrize("schedule", ["single_shift", "diffusers_default"])
@pytest.mark.parametrize(("alpha", "steps"), [(ALPHA_1, 1), (ALPHA_1, 8), (ALPHA_4, 50), (1.0, 5)])
def test_every_solver_uses_the_projects_sigmas(solver: str, schedule: str, alpha: float, steps: int) -> None:
    """The grid a solver steps through, and the σ the denoiser sees, are the project's schedule."""
    expected = inference_sigmas(steps, shift=alpha, schedule=schedule)
    scheduler = make_scheduler(shift=alpha, num_steps=steps, schedule=schedule, solver=solver)
    assert torch.allclose(scheduler_grid(scheduler, solver), expected, atol=1e-5, rtol=0)
    seen = []

    def velocity(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        seen.append(float(sigma[0]))
        return torch.zeros_like(x)

    sample_flow(velocity, torch.randn(2, 3), shift=alpha, num_steps=steps, schedule=schedule, solver=solver)
    grid = expected[:-1].tolist()
    # Heun evaluates at the start of every step and again at its end (but never at σ = 0).
    want = [grid[0]] + [s for s in grid[1:] for _ in range(2)] if solver == "heun" else grid
    assert seen == pytest.approx(want, abs=1e-5)
    if schedule == "single_shift" and alpha > 1 and steps > 1:  # no second shift at the clean end
        assert seen[-1] == pytest.approx(float(shift_once(alpha)), abs=1e-5)


def shift_once(alpha: float) -> torch.Tensor:
    from z3d.diffusion.schedules import shift_sigmas

    return shift_sigmas(torch.tensor(0.001, dtype=torch.float64), alpha)


@pytest.mark.parametrize("solver", SOLVER_NAMES)
@pytest.mark.parametrize("steps", [1, 2, 7])
def test_every_solver_is_exact_on_a_straight_flow(solver: str, steps: int) -> None:
    gen = torch.Generator().manual_seed(3)
    x0, noise = torch.randn(2, 5, generator=gen), torch.randn(2, 5, generator=gen)
    out = sample_flow(lambda x, s: noise - x0, noise, shift=ALPHA_1, num_steps=steps, solver=solver)
    assert (out - x0).abs().max() < 1e-4


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_first_estimate_is_the_clean_estimate_at_sigma_one(solver: str) -> None:
    """return_first_estimate: x_1 − v̂(x_1, 1), the 1-step sample, whatever the steps and solver."""
    gen = torch.Generator().manual_seed(4)
    noise = torch.randn(3, 2, 5, generator=gen)
    velocity = _gaussian_velocity(0.7, 0.5)
    out, first = sample_flow(
        velocity, noise, shift=ALPHA_1, num_steps=50, solver=solver, return_first_estimate=True
    )
    torch.testing.assert_close(first, noise - velocity(noise, torch.ones(3)))
    torch.testing.assert_close(first, sample_flow(velocity, noise, shift=ALPHA_1, num_steps=1, solver=solver))
    torch.testing.assert_close(out, sample_flow(velocity, noise, shift=ALPHA_1, num_steps=50, solver=solver))
    # The exact velocity at σ = 1 points at the data mean: the estimate is E[x0], not a sample.
    torch.testing.assert_close(first, torch.full_like(first, 0.7), atol=1e-5, rtol=0)
    assert float(out.std()) > 0.2  # the samples spread (the data's std is 0.5)


def _gaussian_velocity(mean: float, std: float):
    """The exact velocity of data ~ N(mean, std²) per coordinate (a curved flow)."""

    def velocity(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        sigma = sigma.reshape(-1, *([1] * (x.dim() - 1))).double()
        alpha = 1 - sigma
        var = alpha**2 * std**2 + sigma**2
        x0 = mean + alpha * std**2 / var * (x.double() - alpha * mean)
        return ((x.double() - x0) / sigma).float()

    return velocity


def test_heun_converges_faster_than_euler_on_a_curved_flow() -> None:
    noise = torch.randn(4, 16, generator=torch.Generator().manual_seed(4))
    exact = 2.0 + 0.5 * noise  # the ODE maps ε to mean + std·ε
    velocity = _gaussian_velocity(2.0, 0.5)

    def error(solver: str, steps: int) -> float:
        return float(
            (sample_flow(velocity, noise, shift=3.0, num_steps=steps, solver=solver) - exact).abs().max()
        )

    assert error("euler", 32) < 0.55 * error("euler", 16)  # first order: the error halves
    assert error("heun", 16) < 0.25 * error("euler", 32)  # fewer evaluations (31 vs 32), far closer
    assert error("heun", 32) < error("heun", 16)
