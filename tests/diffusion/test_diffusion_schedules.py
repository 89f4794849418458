"""Flow-matching path, dimension-dependent shift, training σ and the pure Euler step."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.diffusion.schedules import (
    FlowMatchingConfig,
    add_noise,
    dimension_shift,
    euler_step,
    inference_sigmas,
    sample_training_sigmas,
    shift_sigmas,
    velocity_from_x0,
    velocity_target,
    x0_from_velocity,
)
from z3d.utils.config import config_from_dict, config_to_dict


def test_dimension_shift_paper_numbers() -> None:
    # Paper supplement: m = n_target x P x C, n = 4096, P = 1369, C = 2048.
    assert dimension_shift(1, 1369, 2048) == pytest.approx(26.16295, abs=1e-4)
    assert dimension_shift(4, 1369, 2048) == pytest.approx(52.32590, abs=1e-4)
    assert dimension_shift(4, 1369, 2048) == pytest.approx(2 * dimension_shift(1, 1369, 2048))
    assert dimension_shift(1, 64, 64) == pytest.approx(1.0)
    config = FlowMatchingConfig()
    assert config.resolve_shift(num_views=1, num_tokens=1369, dim=2048) == pytest.approx(26.16295, abs=1e-4)
    assert FlowMatchingConfig(shift=3.0).resolve_shift(num_views=4, num_tokens=1369, dim=2048) == 3.0
    with pytest.raises(ValueError, match="num_views"):
        dimension_shift(0, 1369, 2048)


def test_shift_fixes_ends_and_divides_snr() -> None:
    alpha = 26.16295
    sigma = torch.linspace(0.01, 0.99, 50, dtype=torch.float64)
    shifted = shift_sigmas(sigma, alpha)
    assert float(shift_sigmas(torch.tensor(0.0), alpha)) == 0.0
    assert float(shift_sigmas(torch.tensor(1.0), alpha)) == pytest.approx(1.0)
    assert (shifted > sigma).all() and (shifted.diff() > 0).all()
    snr = ((1 - sigma) / sigma) ** 2
    snr_shifted = ((1 - shifted) / shifted) ** 2
    assert torch.allclose(snr_shifted, snr / alpha**2)


def test_path_velocity_and_x0_are_consistent() -> None:
    x0, noise = torch.randn(3, 2, 5, 4), torch.randn(3, 2, 5, 4)
    sigma = torch.tensor([0.0, 0.3, 1.0])
    x_t = add_noise(x0, noise, sigma)
    assert torch.allclose(x_t[0], x0[0]) and torch.allclose(x_t[2], noise[2])
    v = velocity_target(x0, noise)
    assert torch.allclose(x0_from_velocity(x_t, v, sigma), x0, atol=1e-6)
    inner = slice(1, 3)  # σ > 0: the velocity of the true x0 is the path's
    assert torch.allclose(velocity_from_x0(x_t[inner], x0[inner], sigma[inner]), v[inner], atol=1e-5)
    # d x_σ / dσ = ε − x0: a finite difference along the path
    eps = 1e-3
    sigma_b = sigma.clamp(max=1 - eps)
    fd = (add_noise(x0, noise, sigma_b + eps) - add_noise(x0, noise, sigma_b)) / eps
    assert torch.allclose(fd, v, atol=1e-3)


def test_euler_step_is_exact_on_the_straight_path() -> None:
    x0, noise = torch.randn(2, 3, 4, dtype=torch.float64), torch.randn(2, 3, 4, dtype=torch.float64)
    v = velocity_target(x0, noise)
    x = add_noise(x0, noise, torch.tensor([0.8, 0.8]))
    stepped = euler_step(x, v, 0.8, 0.3)
    assert torch.allclose(stepped, add_noise(x0, noise, torch.tensor([0.3, 0.3])))
    # per-sample σ, and purity: inputs are untouched
    x_copy = x.clone()
    per_sample = euler_step(x, v, torch.tensor([0.8, 0.8]), torch.tensor([0.5, 0.0]))
    assert torch.equal(x, x_copy)
    assert torch.allclose(per_sample[1], x0[1])


@pytest.mark.parametrize("sampling", ["logit_normal", "uniform"])
def test_training_sigmas(sampling: str) -> None:
    config = FlowMatchingConfig(train_sigma_sampling=sampling)
    gen = torch.Generator().manual_seed(3)
    raw = sample_training_sigmas(20000, shift=1.0, config=config, generator=gen)
    assert raw.shape == (20000,) and raw.min() >= 0 and raw.max() <= 1
    assert float(raw.median()) == pytest.approx(0.5, abs=0.02)  # both densities are symmetric
    if sampling == "uniform":
        assert float((raw < 0.1).float().mean()) == pytest.approx(0.1, abs=0.01)
    else:  # logit-normal(0, 1) puts 1.4 % below 0.1 (Φ(logit 0.1) = Φ(-2.197))
        assert float((raw < 0.1).float().mean()) == pytest.approx(0.014, abs=0.006)
    alpha = 26.16295
    gen = torch.Generator().manual_seed(3)
    shifted = sample_training_sigmas(20000, shift=alpha, config=config, generator=gen)
    assert torch.allclose(shifted, shift_sigmas(raw, alpha))  # same draws, then shifted


@pytest.mark.parametrize("fraction", [0.25, 1.0])
def test_training_sigmas_at_one(fraction: float) -> None:
    """A share of the draws is exactly 1; the others are the density's own draws, unchanged."""
    density = sample_training_sigmas(
        20000, shift=2.0, config=FlowMatchingConfig(), generator=torch.Generator().manual_seed(5)
    )
    config = FlowMatchingConfig(train_sigma_one_fraction=fraction)
    mixed = sample_training_sigmas(
        20000, shift=2.0, config=config, generator=torch.Generator().manual_seed(5)
    )
    at_one = mixed == 1.0
    assert float(at_one.float().mean()) == pytest.approx(fraction, abs=0.015)
    assert bool((density < 1.0).all())  # the density alone never reaches 1
    assert torch.equal(mixed[~at_one], density[~at_one])


def test_training_sigmas_at_one_refuses_a_share_outside_0_1() -> None:
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="train_sigma_one_fraction"):
            FlowMatchingConfig(train_sigma_one_fraction=bad)


def test_inference_sigmas_grids() -> None:
    alpha = dimension_shift(1, 1369, 2048)
    single = inference_sigmas(50, shift=alpha, schedule="single_shift")
    default = inference_sigmas(50, shift=alpha, schedule="diffusers_default")
    for grid in (single, default):
        assert grid.shape == (51,) and grid[0] == pytest.approx(1.0) and grid[-1] == 0.0
        assert (grid.diff() < 0).all()
    assert float(single[-2]) == pytest.approx(0.02552, abs=1e-4)  # shift(1/1000), RAE's last σ
    assert float(default[-2]) == pytest.approx(0.4066, abs=1e-3)  # the double-shifted tail
    four = inference_sigmas(50, shift=dimension_shift(4, 1369, 2048), schedule="diffusers_default")
    assert float(four[-2]) == pytest.approx(0.7327, abs=1e-3)
    plain = inference_sigmas(50, shift=1.0)
    assert torch.allclose(plain[:-1], torch.linspace(1.0, 0.001, 50))
    with pytest.raises(ValueError, match="num_steps"):
        inference_sigmas(0, shift=1.0)


def test_config_raises_and_roundtrip() -> None:
    with pytest.raises(ValueError, match="inference_schedule"):
        FlowMatchingConfig(inference_schedule="karras")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prediction_target"):
        FlowMatchingConfig(prediction_target="eps")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shift"):
        FlowMatchingConfig(shift=-1.0)
    config = FlowMatchingConfig(inference_schedule="diffusers_default", shift=math.sqrt(2.0))
    assert config_from_dict(FlowMatchingConfig, config_to_dict(config)) == config
    assert FlowMatchingConfig().num_inference_steps == 50
