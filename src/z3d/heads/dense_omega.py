"""VGGT-Ω's dense head (``dense_head.*``): VGGT's DPT trunk with a pixel-shuffle output.

Facts: shared/spec/VGGT.md §9. The trunk is the DPT of :mod:`z3d.heads.dpt` (shared norm,
projects, resize layers, ``layer*_rn``, refinenets, UV positional embedding after each
project), with three differences:

* ``refinenet1`` does not upsample, so the fused map stays at 1/4 of the input resolution;
* there are no ``output_conv1`` / ``output_conv2``: two 1x1 convs ``proj`` (depth) and
  ``proj_conf`` map the fused features to ``r²`` channels each, and ``pixel_shuffle(r)``
  (``r = patch_size / 4``, so 4 for patch 16) restores full resolution;
* the residual units skip over ``z`` (non-in-place ReLU), i.e. ``residual_skip_relu=False``.

Assumption (not stated by the spec): the UV embedding is added only after the projects, as
there is no final-resize stage for the second one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from z3d.heads.dpt import DPTHead, DPTHeadConfig


def omega_dense_head_config(
    *,
    dim_in: int = 2048,
    patch_size: int = 16,
    features: int = 256,
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024),
) -> DPTHeadConfig:
    """The Ω dense-head settings (depth ``exp``, conf ``expp1``, textbook residual skip)."""
    return DPTHeadConfig(
        dim_in=dim_in,
        patch_size=patch_size,
        output_dim=2,
        activation="exp",
        conf_activation="expp1",
        features=features,
        out_channels=out_channels,
        residual_skip_relu=False,
    )


class OmegaDenseHead(DPTHead):
    """Depth + confidence from four taps of patch tokens, at full resolution.

    Args:
        config: a DPT config; ``output_dim`` counts the prediction channels plus one for the
            confidence, and ``patch_size`` must be divisible by 4.
    """

    def __init__(self, config: DPTHeadConfig):
        if config.patch_size % 4 != 0:
            raise ValueError(
                f"OmegaDenseHead: patch_size {config.patch_size} must be divisible by 4 (pixel shuffle)"
            )
        if config.output_dim < 2:
            raise ValueError(
                f"OmegaDenseHead: output_dim {config.output_dim} must be >= 2 (prediction + confidence)"
            )
        super().__init__(config)
        # Ω's head ends in pixel-shuffled 1x1 convs instead of DPT's two output convs.
        del self.scratch.output_conv1
        del self.scratch.output_conv2
        r = self.upsample_factor
        self.proj = nn.Conv2d(config.features, (config.output_dim - 1) * r * r, kernel_size=1)
        self.proj_conf = nn.Conv2d(config.features, r * r, kernel_size=1)

    @property
    def upsample_factor(self) -> int:
        """Pixel-shuffle factor from the 1/4-resolution fused map to full resolution."""
        return self.config.patch_size // 4

    def _forward_frames(self, taps: Sequence[torch.Tensor], h: int, w: int) -> torch.Tensor:
        """``taps``: 4 x [N, h*w, dim_in] -> pre-activation ``[N, output_dim, H, W]``."""
        image_hw = (h * self.config.patch_size, w * self.config.patch_size)
        out = self._fused_features(taps, h, w, image_hw=image_hw, upsample_last=False)  # [N, F, 4h, 4w]
        r = self.upsample_factor
        pred = F.pixel_shuffle(self.proj(out), r)  # [N, output_dim - 1, H, W]
        conf = F.pixel_shuffle(self.proj_conf(out), r)  # [N, 1, H, W]
        return torch.cat([pred, conf], dim=1)  # [N, output_dim, H, W]
