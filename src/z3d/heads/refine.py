"""A learnt pixel-space correction of the conditional mean's depth: the depth refiner.

The frozen DPT head decodes the denoiser's clean tokens into a depth map that is smooth across
the cracks of the forward-splatted source depth and reads the surfaces the sources do see a
second time, a little worse than the sources' own depth (models.md, "Where the one-source gap
comes from"). The refiner reads the error head's three pixel maps (:mod:`z3d.heads.pixel_maps`:
where a source point landed, the head's log confidence, the clamped log gap to the landed
depth) and the estimate's own log depth less its view mean, optionally (``fill_inputs``) two
maps of where the nearest landed point is (:func:`fill_inputs`: its log gap, the log of the
distance to it), optionally also the error head's tokens (the conditional mean's clean
target-tap tokens, the rendered view's), and predicts a per-pixel correction ``δ`` of the log
depth: the refined depth is ``d̂ · exp(δ)``.

Tokens, where read, go through a per-token MLP to ``feature_channels`` maps of the patch's
pixels; with the pixel maps they pass a stack of 3×3 convolutions (residual, dilations ``dilations``: a
receptive field of about 15 pixels at the defaults, enough to fill a splat's cracks from the
landed depth around them); ``coarse_dilations`` adds a branch of the same convolutions at a
quarter of the resolution (:data:`COARSE_POOL`), upsampled and added, for the pixels far from
any landed point (the ones no source sees). The last layer starts at zero, so an untrained refiner returns the
depth unchanged. Trained after the denoiser, on its frozen outputs, by the L1 of the refined log
depth's error with each view's level free (:func:`refine_loss`, :mod:`z3d.probes.error_task`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

from z3d.heads.pixel_maps import NUM_FILL_INPUTS, NUM_PIXEL_INPUTS, fill_inputs, view_gap
from z3d.utils.shapes import check_shapes

__all__ = [
    "COARSE_POOL",
    "MAX_DELTA",
    "DepthRefiner",
    "DepthRefinerConfig",
    "refine_loss",
]

MAX_DELTA = 2.0  # the largest bound of the correction's log depth: a factor e² either way
COARSE_POOL = 4  # the coarse branch's pooling factor


@dataclass(frozen=True, kw_only=True)
class DepthRefinerConfig:
    """Settings of :class:`DepthRefiner`.

    Attributes:
        token_dim: channels of each token input (the backbone's token dim).
        num_token_inputs: token maps read per target (0: none, the pixel maps and the depth
            alone; 1: the conditional mean's clean tokens; 2: those and the rendered view's).
        patch_size: pixels per token side (the backbone's patch size).
        hidden_dim: the per-token MLP's width.
        feature_channels: maps per pixel the tokens contribute.
        conv_channels: width of the pixel convolutions.
        dilations: one residual 3×3 convolution per entry, with that dilation.
        max_delta: the bound of ``|δ|`` (log depth; 0 < ``max_delta`` <= ``MAX_DELTA``). A
            small bound keeps the correction from following a wrong landed depth far, which is
            where a refiner fitted on the training furniture goes wrong on new furniture
            (models.md, "The depth refiner").
        max_view_gap: correct a view only where its landed source points agree with its depth:
            the mean ``|log(d̂ / landed)|`` (clamped to 1, as in the pixel maps) over its landed
            pixels below this; a view with none landed is left as it is. None: every view.
            Where they disagree the sources (the 3DFM's depth of furniture it has not seen, an
            occluder) are not to be followed, and the refiner, which learns to follow them, is
            off for the whole view. It also trains on the views it corrects only.
        fill_inputs: also read :func:`fill_inputs` (the nearest landed pixel's log gap and
            the log distance to it), which reach the pixels no source sees however far they
            are from a landed one.
        coarse_dilations: a branch of residual 3×3 convolutions (these dilations) on the
            features average-pooled by :data:`COARSE_POOL`, upsampled and added before the
            fine ones; empty: none.
    """

    token_dim: int
    num_token_inputs: int = 0
    patch_size: int = 14
    hidden_dim: int = 128
    feature_channels: int = 8
    conv_channels: int = 16
    dilations: tuple[int, ...] = (2, 4, 1)
    max_delta: float = MAX_DELTA
    max_view_gap: float | None = None
    fill_inputs: bool = False
    coarse_dilations: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for name in ("token_dim", "patch_size", "hidden_dim", "feature_channels", "conv_channels"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"DepthRefinerConfig.{name}: expected an integer >= 1, got {value!r}")
        if self.num_token_inputs not in (0, 1, 2) or isinstance(self.num_token_inputs, bool):
            raise ValueError(
                f"DepthRefinerConfig.num_token_inputs: expected 0, 1 or 2, got {self.num_token_inputs!r}"
            )
        for name in ("dilations", "coarse_dilations"):
            dilations = tuple(getattr(self, name))
            if not all(isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= 16 for d in dilations):
                raise ValueError(
                    f"DepthRefinerConfig.{name}: expected integers from 1 to 16, got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, dilations)
        if not isinstance(self.fill_inputs, bool):
            raise ValueError(
                f"DepthRefinerConfig.fill_inputs: expected true or false, got {self.fill_inputs!r}"
            )
        bound, gap = self.max_delta, self.max_view_gap
        if not (_is_number(bound) and 0 < bound <= MAX_DELTA):
            raise ValueError(
                f"DepthRefinerConfig.max_delta: expected a number in (0, {MAX_DELTA}], got {bound!r}"
            )
        if gap is not None and not (_is_number(gap) and gap > 0):
            raise ValueError(f"DepthRefinerConfig.max_view_gap: expected a number > 0 or None, got {gap!r}")
        object.__setattr__(self, "max_delta", float(bound))
        object.__setattr__(self, "max_view_gap", None if gap is None else float(gap))


def _is_number(value: object) -> bool:
    """An int or a float (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class DepthRefiner(nn.Module):
    """Tokens, pixel maps and depth of each target -> a correction ``δ`` of its log depth.

    Args:
        config: the refiner's settings.
    """

    def __init__(self, config: DepthRefinerConfig) -> None:
        super().__init__()
        self.config = config
        c, p = config, config.patch_size
        width = c.token_dim * c.num_token_inputs
        self.token_in, self.token_out, token_maps = None, None, 0
        if c.num_token_inputs > 0:
            self.token_in = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, c.hidden_dim), nn.GELU())
            self.token_out = nn.Linear(c.hidden_dim, c.feature_channels * p * p)
            token_maps = c.feature_channels
        fill_maps = NUM_FILL_INPUTS if c.fill_inputs else 0
        self.conv_in = nn.Conv2d(token_maps + NUM_PIXEL_INPUTS + fill_maps + 1, c.conv_channels, 3, padding=1)
        self.coarse_convs = _residual_convs(c.conv_channels, c.coarse_dilations)
        self.convs = _residual_convs(c.conv_channels, c.dilations)
        self.conv_out = nn.Conv2d(c.conv_channels, 1, 3, padding=1)
        nn.init.zeros_(self.conv_out.weight)  # start as the identity: δ = 0
        nn.init.zeros_(self.conv_out.bias)

    def forward(
        self,
        tokens: Sequence[torch.Tensor],
        pixels: torch.Tensor,
        depth: torch.Tensor,
        *,
        grid: tuple[int, int],
    ) -> torch.Tensor:
        """``δ`` per pixel, clamped to ``±max_delta``; the refined depth is ``depth · exp(δ)``.

        The depth enters as its log less each view's mean, so ``δ`` does not depend on the
        depth's units.

        Shapes:
            tokens ``num_token_inputs x [B, S, P, C]`` (P = h·w), pixels ``[B, S, 3, H, W]``
            (:func:`z3d.heads.pixel_maps.error_pixel_inputs`), depth ``[B, S, H, W]`` (> 0; H =
            h·patch, W = w·patch) -> ``[B, S, H, W]``.
        """
        if len(tokens) != self.config.num_token_inputs:
            raise ValueError(
                f"DepthRefiner: expected {self.config.num_token_inputs} token inputs, got {len(tokens)}"
            )
        h, w = grid
        p = self.config.patch_size
        check_shapes(
            **{f"tokens[{k}]": (t, "B S P C") for k, t in enumerate(tokens)},
            pixels=(pixels, "B S K H W"),
            depth=(depth, "B S H W"),
        )  # tokens: none with num_token_inputs 0
        B, S = depth.shape[:2]
        log_depth = depth.float().clamp_min(1e-6).log().flatten(0, 1)  # [B·S, H, W]
        log_depth = log_depth - log_depth.mean(dim=(-2, -1), keepdim=True)
        maps = [pixels.float().flatten(0, 1), log_depth[:, None]]  # [B·S, 3, H, W], [B·S, 1, H, W]
        if self.config.fill_inputs:
            maps.append(fill_inputs(pixels).flatten(0, 1))  # [B·S, 2, H, W]
        if self.token_in is not None:
            hidden = self.token_in(torch.cat([t.float() for t in tokens], dim=-1))  # [B, S, P, D]
            maps.insert(0, rearrange(
                self.token_out(hidden), "b s (h w) (f p q) -> (b s) f (h p) (w q)", h=h, w=w, p=p, q=p
            ))  # fmt: skip  # [B·S, F, H, W]
        x = torch.cat(maps, dim=1)  # [B·S, (F +) 4 (+ 2), H, W]
        x = F.gelu(self.conv_in(x))  # [B·S, W, H, W]
        if len(self.coarse_convs) > 0:
            coarse = _run_residual(self.coarse_convs, F.avg_pool2d(x, COARSE_POOL, ceil_mode=True))
            x = x + F.interpolate(coarse, size=x.shape[-2:], mode="bilinear", align_corners=False)
        x = _run_residual(self.convs, x)
        delta = self.conv_out(x)  # [B·S, 1, H, W]
        bound = self.config.max_delta
        delta = delta.clamp(-bound, bound).reshape(B, S, h * p, w * p)
        if self.config.max_view_gap is not None:
            delta = delta * self.corrects(pixels)[..., None, None]
        return delta

    def corrects(self, pixels: torch.Tensor) -> torch.Tensor:
        """Which views the refiner corrects: all without ``max_view_gap``, else those whose
        :func:`view_gap` is below it.

        Shapes:
            pixels ``[..., 3, H, W]`` -> bool ``[...]``.
        """
        if self.config.max_view_gap is None:
            return torch.ones(pixels.shape[:-3], dtype=torch.bool, device=pixels.device)
        return view_gap(pixels) < self.config.max_view_gap


def _residual_convs(channels: int, dilations: Sequence[int]) -> nn.ModuleList:
    """One 3×3 convolution per dilation, width ``channels``, padded to keep the size."""
    return nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=d, dilation=d) for d in dilations)


def _run_residual(convs: nn.ModuleList, x: torch.Tensor) -> torch.Tensor:
    """``x + gelu(conv(x))`` through each convolution in turn."""
    for conv in convs:
        x = x + F.gelu(conv(x))
    return x


def refine_loss(delta: torch.Tensor, residual: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean over views of the mean |r + δ − level| on their valid pixels, ``level`` each view's
    mean of ``r + δ``: the refined log depth's error, less the offset the evaluation's per-view
    alignment removes.

    Args:
        delta: the refiner's correction.
        residual: the unrefined estimate's ``log d̂ − log d`` (any value off the valid pixels).
        valid: the GT-valid pixels.

    Shapes:
        delta, residual, valid ``[..., H, W]`` -> scalar.
    """
    weight = valid.float()
    count = weight.sum(dim=(-2, -1), keepdim=True).clamp_min(1.0)  # [..., 1, 1]
    refined = residual + delta
    level = (refined * weight).sum(dim=(-2, -1), keepdim=True) / count
    per_view = ((refined - level).abs() * weight).sum(dim=(-2, -1), keepdim=True) / count
    return per_view.mean()
