"""Token standardisation (DECISIONS §3; RAE's latent normalisation, DIFFUSION.md §2.5).

The diffused target tokens are standardised per channel, ``(x − μ) / σ``, with μ and σ
measured once on a calibration set of target tokens. The statistics are persistent buffers,
so they are saved in the checkpoint next to the denoiser; tokens are normalised before
noising and denormalised before decoding. The shift rule assumes roughly unit-variance data.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


class TokenStandardizer(nn.Module):
    """Per-channel mean/std of tokens, stored as persistent buffers.

    Args:
        dim: number of channels ``C``.
        eps: floor on the standard deviation, so a constant channel does not divide by zero.

    Shapes:
        tokens ``[..., C]`` -> ``[..., C]``.
    """

    mean: torch.Tensor
    std: torch.Tensor
    num_calibration_tokens: torch.Tensor

    def __init__(self, dim: int, *, eps: float = 1e-6) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"TokenStandardizer: dim must be >= 1, got {dim}")
        self.dim = dim
        self.eps = eps
        # Identity until calibrated; persistent so that checkpoints carry the statistics.
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.register_buffer("num_calibration_tokens", torch.zeros((), dtype=torch.int64))

    @property
    def is_calibrated(self) -> bool:
        return int(self.num_calibration_tokens) > 0

    @torch.no_grad()
    def calibrate(self, batches: Iterable[torch.Tensor]) -> TokenStandardizer:
        """Measure the per-channel mean and std over all tokens of ``batches`` (float64 sums).

        Args:
            batches: token tensors ``[..., C]`` (e.g. the layer-17 target tokens of a
                calibration set); every leading position counts as one token.

        Returns:
            ``self``, with ``mean``, ``std`` and ``num_calibration_tokens`` set.

        Raises:
            ValueError: a batch has the wrong channel count or non-finite values, or there
                are no tokens at all.
        """
        total = torch.zeros(self.dim, dtype=torch.float64)
        total_sq = torch.zeros(self.dim, dtype=torch.float64)
        count = 0
        for batch_idx, tokens in enumerate(batches):
            if tokens.shape[-1] != self.dim:
                raise ValueError(
                    f"calibrate: batch {batch_idx} has {tokens.shape[-1]} channels, expected {self.dim}"
                )
            flat = tokens.detach().reshape(-1, self.dim).to(device="cpu", dtype=torch.float64)  # (N, C)
            if not torch.isfinite(flat).all():
                raise ValueError(f"calibrate: batch {batch_idx} has non-finite values")
            if flat.shape[0] == 0:
                continue
            # Shift by the first batch's mean so the sum of squares does not cancel catastrophically.
            if count == 0:
                pivot = flat.mean(dim=0)
            centred = flat - pivot
            total += centred.sum(dim=0)
            total_sq += (centred * centred).sum(dim=0)
            count += flat.shape[0]
        if count == 0:
            raise ValueError("calibrate: no tokens in the calibration set")
        mean_centred = total / count
        var = (total_sq / count - mean_centred**2).clamp_min(0.0)
        self.mean.copy_((pivot + mean_centred).to(self.mean))
        self.std.copy_(var.sqrt().clamp_min(self.eps).to(self.std))
        self.num_calibration_tokens.fill_(count)
        return self

    def normalize(self, tokens: torch.Tensor) -> torch.Tensor:
        """``(x − μ) / σ`` per channel.

        Shapes:
            tokens ``[..., C]`` -> ``[..., C]``.
        """
        self._check(tokens, "tokens")
        return (tokens - self.mean.to(tokens.dtype)) / self.std.to(tokens.dtype)

    def denormalize(self, tokens: torch.Tensor) -> torch.Tensor:
        """``x·σ + μ`` per channel (the inverse of :meth:`normalize`).

        Shapes:
            tokens ``[..., C]`` -> ``[..., C]``.
        """
        self._check(tokens, "tokens")
        return tokens * self.std.to(tokens.dtype) + self.mean.to(tokens.dtype)

    def _check(self, tokens: torch.Tensor, field: str) -> None:
        if tokens.shape[-1] != self.dim:
            raise ValueError(
                f"{field}: expected {self.dim} channels in the last dim, got shape {tuple(tokens.shape)}"
            )

    def extra_repr(self) -> str:
        return f"dim={self.dim}, eps={self.eps}, calibrated={self.is_calibrated}"
