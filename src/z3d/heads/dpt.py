"""DPT dense head as used by VGGT's ``depth_head`` / ``point_head`` (and WorldMirror's heads).

Facts: shared/spec/VGGT.md §4 and §11. The head consumes the *patch* tokens of four
aggregator taps; which layers those are is the backbone's ``out_indices``, never a literal
here. Two numerics quirks are reproduced on purpose: the residual conv units skip over
``relu(z)`` (the official code's in-place ReLU overwrites its input), and every resize is
bilinear with ``align_corners=True``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from z3d.utils.shapes import check_shapes

Activation = Literal["exp", "inv_log", "linear", "norm"]
ConfActivation = Literal["expp1", "exp", "sigmoid", "none"]


@dataclass(frozen=True, kw_only=True)
class DPTHeadConfig:
    """DPT head hyper-parameters (defaults: VGGT-1B depth head).

    ``dim_in`` is the token width of each tap (2C for VGGT: frame ‖ global).
    """

    dim_in: int = 2048
    patch_size: int = 14
    output_dim: int = 2
    activation: Activation = "exp"
    conf_activation: ConfActivation = "expp1"
    features: int = 256
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    head_features_2: int = 32
    pos_embed: bool = True
    residual_skip_relu: bool = True  # VGGT quirk; False gives the textbook z skip (VGGT-Ω)
    frames_chunk_size: int = 8


def _uv_grid(h: int, w: int, aspect_ratio: float, *, device, dtype) -> torch.Tensor:
    """Normalised (u, v) coordinates ``[h, w, 2]`` spanning the image's aspect ratio."""
    diag = (aspect_ratio**2 + 1) ** 0.5
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    u = torch.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, steps=w, dtype=dtype, device=device)
    v = torch.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, steps=h, dtype=dtype, device=device)
    uu, vv = torch.meshgrid(u, v, indexing="xy")  # [h, w] each
    return torch.stack([uu, vv], dim=-1)  # [h, w, 2]


def _sincos(coord: torch.Tensor, dim: int, omega_0: float = 100.0) -> torch.Tensor:
    """``[n]`` -> ``[n, dim]`` as [sin(p·ω), cos(p·ω)], ω_m = omega_0^(-m/(dim/2)), in float64."""
    omega = torch.arange(dim // 2, dtype=torch.float64, device=coord.device) / (dim / 2.0)
    omega = 1.0 / omega_0**omega  # [dim/2]
    angles = coord.reshape(-1).double()[:, None] * omega[None]  # [n, dim/2]
    return torch.cat([angles.sin(), angles.cos()], dim=1).float()  # [n, dim]


def uv_pos_embed(h: int, w: int, channels: int, aspect_ratio: float, *, device, dtype) -> torch.Tensor:
    """DPT's UV sin/cos embedding ``[channels, h, w]`` (channel order sin u, cos u, sin v, cos v)."""
    grid = _uv_grid(h, w, aspect_ratio, device=device, dtype=torch.float32).reshape(-1, 2)  # [h*w, 2]
    emb = torch.cat(
        [_sincos(grid[:, 0], channels // 2), _sincos(grid[:, 1], channels // 2)], dim=-1
    )  # [h*w, Cf]
    return emb.reshape(h, w, channels).permute(2, 0, 1).to(dtype)  # [Cf, h, w]


class ResidualConvUnit(nn.Module):
    """``conv2(relu(conv1(relu(z)))) + skip`` with ``skip = relu(z)`` (VGGT) or ``z``."""

    def __init__(self, features: int, *, skip_relu: bool):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.skip_relu = skip_relu

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        r = F.relu(z)
        out = self.conv2(F.relu(self.conv1(r)))
        return out + (r if self.skip_relu else z)


class FeatureFusionBlock(nn.Module):
    """RefineNet-style fusion: add the skip's RCU, refine, upsample, 1x1 conv."""

    def __init__(self, features: int, *, has_residual: bool, skip_relu: bool):
        super().__init__()
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features, skip_relu=skip_relu)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features, skip_relu=skip_relu)
        self.out_conv = nn.Conv2d(features, features, 1, bias=True)

    def forward(
        self, x: torch.Tensor, skip: torch.Tensor | None = None, *, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        if self.has_residual:
            if skip is None:
                raise ValueError("FeatureFusionBlock: this block fuses a skip input, none given")
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Scratch(nn.Module):
    """Container that reproduces the official ``scratch.*`` key names."""

    def __init__(self, c: DPTHeadConfig):
        super().__init__()
        f = c.features
        for i, oc in enumerate(c.out_channels, start=1):
            setattr(self, f"layer{i}_rn", nn.Conv2d(oc, f, 3, padding=1, bias=False))
        for i in (1, 2, 3, 4):
            block = FeatureFusionBlock(f, has_residual=(i != 4), skip_relu=c.residual_skip_relu)
            setattr(self, f"refinenet{i}", block)
        self.output_conv1 = nn.Conv2d(f, f // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(f // 2, c.head_features_2, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c.head_features_2, c.output_dim, 1),
        )


def activate(x: torch.Tensor, kind: str) -> torch.Tensor:
    """The output activations of VGGT's heads (``exp``, ``inv_log``, ``expp1``, ...)."""
    if kind == "exp":
        return torch.exp(x)
    if kind == "inv_log":
        return torch.sign(x) * torch.expm1(torch.abs(x))
    if kind == "expp1":
        return 1 + torch.exp(x)
    if kind == "sigmoid":
        return torch.sigmoid(x)
    if kind == "norm":
        return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    if kind in ("linear", "none"):
        return x
    raise ValueError(f"activate: unknown activation {kind!r}")


class DPTHead(nn.Module):
    """Dense prediction from four taps of patch tokens.

    Args:
        config: the head hyper-parameters.
    """

    def __init__(self, config: DPTHeadConfig):
        super().__init__()
        self.config = config
        c = config
        self.norm = nn.LayerNorm(c.dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(c.dim_in, oc, 1) for oc in c.out_channels)
        oc = c.out_channels
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = _Scratch(c)

    def _add_pos(self, x: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        if not self.config.pos_embed:
            return x
        H, W = image_hw
        emb = uv_pos_embed(x.shape[-2], x.shape[-1], x.shape[1], W / H, device=x.device, dtype=x.dtype)
        return x + 0.1 * emb[None]

    def _fused_features(
        self, taps: Sequence[torch.Tensor], h: int, w: int, *, image_hw: tuple[int, int], upsample_last: bool
    ) -> torch.Tensor:
        """``taps``: 4 x [N, h*w, dim_in] -> the fused feature map ``[N, F, 8h, 8w]``.

        The last fusion block upsamples x2 (DPT); with ``upsample_last=False`` it keeps the finest
        tap's size, ``[N, F, 4h, 4w]`` (VGGT-Ω's pixel-shuffle head).
        """
        feats = []
        for k, tokens in enumerate(taps):
            x = self.norm(tokens)  # [N, h*w, dim_in]
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[-1], h, w)  # [N, dim_in, h, w]
            x = self._add_pos(self.projects[k](x), image_hw)  # [N, oc_k, h, w]
            feats.append(self.resize_layers[k](x))  # 4h, 2h, h, h/2
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{i + 1}_rn")(f) for i, f in enumerate(feats))
        out = s.refinenet4(l4, size=l3.shape[2:])
        out = s.refinenet3(out, l3, size=l2.shape[2:])
        out = s.refinenet2(out, l2, size=l1.shape[2:])
        return s.refinenet1(out, l1, size=None if upsample_last else l1.shape[2:])  # [N, F, 8h or 4h, ...]

    def _forward_frames(self, taps: Sequence[torch.Tensor], h: int, w: int) -> torch.Tensor:
        """``taps``: 4 x [N, h*w, dim_in] -> pre-activation ``[N, output_dim, H, W]``."""
        ps = self.config.patch_size
        image_hw = (h * ps, w * ps)
        out = self._fused_features(taps, h, w, image_hw=image_hw, upsample_last=True)  # [N, F, 8h, 8w]
        s = self.scratch
        out = s.output_conv1(out)  # [N, F/2, 8h, 8w]
        out = F.interpolate(out, size=image_hw, mode="bilinear", align_corners=True)  # [N, F/2, H, W]
        out = self._add_pos(out, image_hw)
        return s.output_conv2(out)  # [N, output_dim, H, W]

    def forward(
        self, taps: Sequence[torch.Tensor], *, grid: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode four taps of patch tokens.

        Args:
            taps: four tensors of patch tokens (special tokens already dropped).
            grid: the patch grid (h, w); the output is (h·patch, w·patch) pixels.

        Returns:
            ``(pred, conf)``: pred ``[B, S, H, W, output_dim - 1]`` activated, conf ``[B, S, H, W]``.

        Shapes:
            taps[k]: B S P C with P = h*w
        """
        if len(taps) != len(self.config.out_channels):
            raise ValueError(f"DPTHead: expected {len(self.config.out_channels)} taps, got {len(taps)}")
        dims = check_shapes(**{f"taps[{k}]": (t, "B S P C") for k, t in enumerate(taps)})
        h, w = grid
        if dims and dims["P"] != h * w:
            raise ValueError(f"DPTHead: taps have P={dims['P']} tokens, the grid {h}x{w} needs {h * w}")
        if dims and dims["C"] != self.config.dim_in:
            raise ValueError(
                f"DPTHead: taps have width {dims['C']}, the head expects dim_in={self.config.dim_in}"
            )
        B, S = taps[0].shape[:2]
        chunk = self.config.frames_chunk_size or S
        raw = []
        for start in range(0, S, chunk):  # frames are independent: chunking only bounds memory
            frames = [t[:, start : start + chunk].reshape(-1, *t.shape[2:]) for t in taps]  # [B*s, P, C]
            out = self._forward_frames(frames, h, w)  # [B*s, output_dim, H, W]
            raw.append(out.reshape(B, -1, *out.shape[1:]))  # [B, s, output_dim, H, W]
        out = torch.cat(raw, dim=1)  # [B, S, output_dim, H, W]
        out = out.permute(0, 1, 3, 4, 2)  # [B, S, H, W, output_dim]
        pred = activate(out[..., :-1], self.config.activation)
        conf = activate(out[..., -1], self.config.conf_activation)
        return pred, conf

    def forward_raw(self, taps: Sequence[torch.Tensor], *, grid: tuple[int, int]) -> torch.Tensor:
        """The pre-activation map ``[B*S, output_dim, H, W]`` (for debugging and probes)."""
        frames = [t.reshape(-1, *t.shape[2:]) for t in taps]  # [B*S, P, C]
        return self._forward_frames(frames, *grid)
