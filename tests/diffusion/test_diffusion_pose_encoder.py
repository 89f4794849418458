"""Pose encoder: Fourier features of the 12-d relative pose + MLP (DECISIONS §4)."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.diffusion.pose_encoder import PoseEncoder, PoseEncoderConfig, fourier_features, fourier_frequencies
from z3d.utils.config import config_from_dict, config_to_dict


@pytest.mark.parametrize(("batch", "num_views"), [(1, 1), (2, 4), (3, 3)])
def test_shapes(batch: int, num_views: int) -> None:
    encoder = PoseEncoder(PoseEncoderConfig(), out_dim=24)
    out = encoder(torch.randn(batch, num_views, 12))
    assert out.shape == (batch, num_views, 24)
    assert torch.isfinite(out).all()


def test_frequencies_log_spaced_octaves() -> None:
    config = PoseEncoderConfig()
    freqs = fourier_frequencies(config)
    assert freqs.shape == (8,)
    assert freqs[0] == pytest.approx(math.pi)
    ratios = freqs[1:] / freqs[:-1]
    assert torch.allclose(ratios, torch.full_like(ratios, 2.0))  # log-spaced: constant ratio
    assert config.feature_dim == 12 * (2 * 8 + 1)


def test_fourier_features_values_and_layout() -> None:
    config = PoseEncoderConfig(num_bands=3, base_frequency=0.5)
    pose = torch.randn(2, 5, 12, dtype=torch.float64)
    freqs = fourier_frequencies(config)
    features = fourier_features(pose, freqs, include_input=True)
    assert features.shape == (2, 5, 12 * 7)
    per_number = features.reshape(2, 5, 12, 7)
    assert torch.equal(per_number[..., 0], pose)  # raw value first
    for k, f in enumerate([0.5, 1.0, 2.0]):
        assert torch.allclose(per_number[..., 1 + k], torch.sin(f * pose))
        assert torch.allclose(per_number[..., 4 + k], torch.cos(f * pose))
    without_raw = fourier_features(pose, freqs, include_input=False)
    assert torch.equal(without_raw.reshape(2, 5, 12, 6), per_number[..., 1:])


def test_distinct_poses_give_distinct_embeddings() -> None:
    encoder = PoseEncoder(PoseEncoderConfig(), out_dim=16)
    pose = torch.zeros(1, 2, 12)
    pose[0, 1, 3] = 0.25  # second view translated along x
    out = encoder(pose)
    assert not torch.allclose(out[0, 0], out[0, 1])


def test_raises() -> None:
    encoder = PoseEncoder(PoseEncoderConfig(), out_dim=8)
    with pytest.raises(ValueError, match="pose12"):
        encoder(torch.randn(2, 3, 11))
    with pytest.raises(ValueError, match="pose12"):
        encoder(torch.zeros(2, 3, 12, dtype=torch.int64))
    with pytest.raises(ValueError, match="num_bands"):
        PoseEncoderConfig(num_bands=-1)
    with pytest.raises(ValueError, match="base_frequency"):
        PoseEncoderConfig(base_frequency=0.0)


def test_config_roundtrip() -> None:
    config = PoseEncoderConfig(num_bands=4, include_input=False)
    assert config_from_dict(PoseEncoderConfig, config_to_dict(config)) == config
    encoder = PoseEncoder(config, out_dim=8)
    reloaded = PoseEncoder(config_from_dict(PoseEncoderConfig, config_to_dict(config)), out_dim=8)
    reloaded.load_state_dict(encoder.state_dict(), strict=True)
    pose = torch.randn(2, 2, 12)
    assert torch.equal(encoder(pose), reloaded(pose))
