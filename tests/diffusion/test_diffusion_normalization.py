"""Token standardisation: calibration, inverse, checkpointed statistics (DECISIONS §3)."""

from __future__ import annotations

import pytest
import torch

from z3d.diffusion.normalization import TokenStandardizer


def _tokens(seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    mean = torch.tensor([100.0, -3.0, 0.0, 7.5])
    std = torch.tensor([0.01, 2.0, 1.0, 30.0])
    return torch.randn(8, 3, 50, 4, generator=gen) * std + mean  # [B, S, P, C]


def test_calibrate_normalize_denormalize() -> None:
    tokens = _tokens()
    standardizer = TokenStandardizer(4)
    assert not standardizer.is_calibrated
    assert torch.equal(standardizer.normalize(tokens), tokens)  # identity before calibration
    standardizer.calibrate([tokens])
    assert standardizer.is_calibrated and int(standardizer.num_calibration_tokens) == 8 * 3 * 50
    flat = tokens.reshape(-1, 4).double()
    assert torch.allclose(standardizer.mean.double(), flat.mean(0), rtol=1e-5)
    assert torch.allclose(standardizer.std.double(), flat.std(0, unbiased=False), rtol=1e-4)
    normed = standardizer.normalize(tokens)
    assert torch.allclose(normed.reshape(-1, 4).mean(0), torch.zeros(4), atol=1e-3)
    assert torch.allclose(normed.reshape(-1, 4).std(0, unbiased=False), torch.ones(4), atol=1e-3)
    assert torch.allclose(standardizer.denormalize(normed), tokens, rtol=1e-5, atol=1e-4)


def test_streaming_equals_one_batch() -> None:
    tokens = _tokens(1)
    whole = TokenStandardizer(4).calibrate([tokens])
    streamed = TokenStandardizer(4).calibrate(iter(tokens.split(3)))  # a generator of batches
    assert torch.allclose(whole.mean, streamed.mean, rtol=1e-6)
    assert torch.allclose(whole.std, streamed.std, rtol=1e-6)


def test_statistics_are_checkpointed() -> None:
    standardizer = TokenStandardizer(4).calibrate([_tokens()])
    state = standardizer.state_dict()
    assert set(state) == {"mean", "std", "num_calibration_tokens"}
    reloaded = TokenStandardizer(4)
    reloaded.load_state_dict(state, strict=True)
    assert reloaded.is_calibrated
    x = torch.randn(2, 4)
    assert torch.equal(reloaded.normalize(x), standardizer.normalize(x))


def test_constant_channel_does_not_divide_by_zero() -> None:
    tokens = torch.randn(100, 3)
    tokens[:, 1] = 5.0
    standardizer = TokenStandardizer(3).calibrate([tokens])
    assert torch.isfinite(standardizer.normalize(tokens)).all()


def test_raises() -> None:
    standardizer = TokenStandardizer(4)
    with pytest.raises(ValueError, match="channels"):
        standardizer.calibrate([torch.randn(5, 3)])
    with pytest.raises(ValueError, match="non-finite"):
        standardizer.calibrate([torch.full((5, 4), float("nan"))])
    with pytest.raises(ValueError, match="no tokens"):
        standardizer.calibrate([])
    with pytest.raises(ValueError, match="tokens"):
        standardizer.normalize(torch.randn(2, 5))
