"""A learnt per-pixel error scale of a point estimate: a Laplace fit of its log-depth error.

The denoiser's conditional mean is one depth map; how far it is off varies over the view (an
object the sources never saw, a wall they saw head-on). The error head reads what the model
had and made for a target, its clean target-tap tokens (the conditional mean's), the rendered
view's tokens it was conditioned on, and three pixel maps (where a source point landed, the
frozen DPT head's confidence, how far the estimate is from the landed depth:
:mod:`z3d.heads.pixel_maps`; optionally two more, of the nearest landed pixel), and predicts
``log b`` per pixel, the scale of a Laplace law of the residual ``r = log d̂ − log d``: trained
by its negative log-likelihood ``|r| / b + log b`` (:func:`laplace_nll`), whose minimiser is
``b = E|r|``, so ``b · d̂`` is the expected absolute error in depth units.

Tokens go through a per-token MLP (optionally mixing each token with its neighbours on the
patch grid) to ``feature_channels`` maps of the patch's pixels (or, ``token_upsample=
"bilinear"``, maps interpolated between patch centres); the pixel maps join them in two 3×3
convolutions. Trained after the denoiser, on its frozen outputs
(:mod:`z3d.probes.error_task`, with each view's level free: :func:`laplace_nll`); it never
changes the depth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

from z3d.heads.pixel_maps import NUM_FILL_INPUTS, NUM_PIXEL_INPUTS, fill_inputs
from z3d.utils.shapes import check_shapes

__all__ = ["ErrorHead", "ErrorHeadConfig", "laplace_nll"]

LOG_SCALE_RANGE = (-7.0, 3.0)  # b from 1e-3 to 20 in log-depth units


@dataclass(frozen=True, kw_only=True)
class ErrorHeadConfig:
    """Settings of :class:`ErrorHead`.

    Attributes:
        token_dim: channels of each token input (the backbone's token dim).
        num_token_inputs: token maps read per target (2: the clean tokens and the rendered
            view's; 1: the clean tokens alone).
        patch_size: pixels per token side (the backbone's patch size).
        hidden_dim: the per-token MLP's width.
        token_kernel: the kernel of a convolution over the patch grid between the MLP's two
            layers (1: each token alone; 3: each token with its 8 neighbours).
        feature_channels: maps per pixel the tokens contribute.
        token_upsample: how token features become pixel maps: ``"patch"``, each token's own
            ``feature_channels`` values for each of its patch's pixels (a linear unpatchify);
            ``"bilinear"``, ``feature_channels`` values per token interpolated bilinearly
            between patch centres (no patch borders).
        conv_channels: width of the pixel convolutions.
        fill_inputs: also read :func:`z3d.heads.pixel_maps.fill_inputs` (the nearest landed
            pixel's log gap and the log distance to it): how far a pixel is from anything a
            source saw, which a 3×3 convolution of the landed mask cannot tell beyond a few
            pixels.
    """

    token_dim: int
    num_token_inputs: int = 2
    patch_size: int = 14
    hidden_dim: int = 128
    token_kernel: int = 1
    feature_channels: int = 4
    token_upsample: Literal["patch", "bilinear"] = "patch"
    conv_channels: int = 16
    fill_inputs: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.fill_inputs, bool):
            raise ValueError(f"ErrorHeadConfig.fill_inputs: expected true or false, got {self.fill_inputs!r}")
        if self.token_upsample not in ("patch", "bilinear"):
            raise ValueError(
                f"ErrorHeadConfig.token_upsample: expected 'patch' or 'bilinear', got {self.token_upsample!r}"
            )
        if self.token_kernel not in (1, 3, 5):
            raise ValueError(f"ErrorHeadConfig.token_kernel: expected 1, 3 or 5, got {self.token_kernel!r}")
        for name in (
            "token_dim",
            "num_token_inputs",
            "patch_size",
            "hidden_dim",
            "feature_channels",
            "conv_channels",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ErrorHeadConfig.{name}: expected an integer >= 1, got {value!r}")


class ErrorHead(nn.Module):
    """Tokens and pixel maps of each target -> ``log b`` of its depth's log error, per pixel.

    Args:
        config: the head's settings.
    """

    def __init__(self, config: ErrorHeadConfig) -> None:
        super().__init__()
        self.config = config
        c, p = config, config.patch_size
        width = c.token_dim * c.num_token_inputs
        self.token_in = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, c.hidden_dim), nn.GELU())
        self.token_mix = (
            None
            if c.token_kernel == 1
            else nn.Conv2d(c.hidden_dim, c.hidden_dim, c.token_kernel, padding=c.token_kernel // 2)
        )
        per_token = c.feature_channels * p * p if c.token_upsample == "patch" else c.feature_channels
        self.token_out = nn.Linear(c.hidden_dim, per_token)
        fill_maps = NUM_FILL_INPUTS if c.fill_inputs else 0
        self.conv1 = nn.Conv2d(
            c.feature_channels + NUM_PIXEL_INPUTS + fill_maps, c.conv_channels, 3, padding=1
        )
        self.conv2 = nn.Conv2d(c.conv_channels, 1, 3, padding=1)
        # Start at a constant b = e^-2 ≈ 0.14 (about the toy model's mean |r|): zero last layer.
        nn.init.zeros_(self.conv2.weight)
        nn.init.constant_(self.conv2.bias, -2.0)

    def forward(
        self, tokens: Sequence[torch.Tensor], pixels: torch.Tensor, *, grid: tuple[int, int]
    ) -> torch.Tensor:
        """``log b`` per pixel, clamped to ``LOG_SCALE_RANGE``.

        Shapes:
            tokens ``num_token_inputs x [B, S, P, C]`` (P = h·w), pixels ``[B, S, 3, H, W]``
            (H = h·patch, W = w·patch; :func:`z3d.heads.pixel_maps.error_pixel_inputs`) -> ``[B, S, H, W]``.
        """
        if len(tokens) != self.config.num_token_inputs:
            raise ValueError(
                f"ErrorHead: expected {self.config.num_token_inputs} token inputs, got {len(tokens)}"
            )
        h, w = grid
        p = self.config.patch_size
        check_shapes(
            **{f"tokens[{k}]": (t, "B S P C") for k, t in enumerate(tokens)},
            pixels=(pixels, "B S K H W"),
        )
        B, S = pixels.shape[:2]
        hidden = self.token_in(torch.cat([t.float() for t in tokens], dim=-1))  # [B, S, P, D]
        if self.token_mix is not None:
            grid_maps = rearrange(hidden, "b s (h w) d -> (b s) d h w", h=h, w=w)  # [B·S, D, h, w]
            mixed = F.gelu(self.token_mix(grid_maps))
            hidden = hidden + rearrange(mixed, "(b s) d h w -> b s (h w) d", b=B, s=S)  # [B, S, P, D]
        feats = self.token_out(hidden)  # [B, S, P, F·p·p] or [B, S, P, F]
        if self.config.token_upsample == "patch":
            maps = rearrange(
                feats, "b s (h w) (f p q) -> (b s) f (h p) (w q)", h=h, w=w, p=p, q=p
            )  # [B·S, F, H, W]
        else:
            coarse = rearrange(feats, "b s (h w) f -> (b s) f h w", h=h, w=w)  # [B·S, F, h, w]
            maps = F.interpolate(coarse, size=(h * p, w * p), mode="bilinear", align_corners=False)
        parts = [maps, pixels.float().flatten(0, 1)]  # [B·S, F, H, W], [B·S, 3, H, W]
        if self.config.fill_inputs:
            parts.append(fill_inputs(pixels).flatten(0, 1))  # [B·S, 2, H, W]
        x = torch.cat(parts, dim=1)  # [B·S, F + 3 (+ 2), H, W]
        log_b = self.conv2(F.gelu(self.conv1(x)))  # [B·S, 1, H, W]
        return log_b.clamp(*LOG_SCALE_RANGE).reshape(B, S, h * p, w * p)


def laplace_nll(
    log_b: torch.Tensor, residual: torch.Tensor, valid: torch.Tensor, *, free_level: bool = False
) -> torch.Tensor:
    """Mean over valid pixels of ``|r| / b + log b`` (the Laplace negative log-likelihood less log 2).

    With ``free_level``, each view's ``log b`` is first shifted by the constant that minimises its
    own NLL, ``log mean(|r| / b)`` (closed form), so that only the pattern of ``b`` within a view
    is scored, not its level: the view's mean error is mostly a global offset of the whole view
    (its scale), which no pixel can tell apart and the ranking of pixels ignores.

    Shapes:
        log_b, residual, valid ``[..., H, W]`` -> scalar.
    """
    weight = valid.float()
    if free_level:
        count = weight.sum(dim=(-2, -1), keepdim=True).clamp_min(1.0)  # [..., 1, 1]
        scaled = (residual.abs() * torch.exp(-log_b) * weight).sum(dim=(-2, -1), keepdim=True) / count
        log_b = log_b + scaled.clamp_min(1e-12).log()
    nll = residual.abs() * torch.exp(-log_b) + log_b
    return (nll * weight).sum() / weight.sum().clamp_min(1.0)
