"""The Z3D denoiser f_θ: a DiT over 3DFM patch tokens (paper §3.2, supplement Tab. 2).

Reads in the table's order:

1. ``TimestepEmbedder``: sinusoid of ``1000·σ`` -> MLP (DiT).
2. ``PoseEncoder``: 12-d relative pose per target view -> width; added to the time
   embedding, so the adaLN conditioning differs per target view.
3. The noisy target tokens get a fixed 2D sin-cos position embedding of their view's patch
   grid, and 2D RoPE in self-attention (rectangular ``h x w`` grids).
4. ``DiTBlock`` x depth: adaLN-Zero self-attention over *all* target tokens of a sample
   (all target views attend jointly), cross-attention to the source tokens of all taps,
   adaLN-Zero MLP.
5. ``FinalLayer``: adaLN-Zero cross-attention + MLP, then a zero-initialised linear to the
   token dimension: the predicted flow velocity ``ε − x0`` (or, with
   ``DiTConfig.prediction="sample"``, the clean tokens, returned as their velocity).

Camera conditioning (``DiTConfig.camera_conditioning``): ``"pose12"`` is the paper's (the
12-d pose through adaLN only). ``"rays"`` adds, on top, an embedding of every target token's
patch-centre Plücker ray to that token and of every source token's ray to its context entry
(this carries the intrinsics). ``"rays_prior"`` also adds, to each target token, an embedding
of the sources' depth reprojected into that patch (log-depth and coverage on a sub-grid of
cells). ``"rays_warp"`` adds, on top of that, the token-space reprojection: the
(standardised) target-tap token of the source patch that sees the target patch's surface, and
a flag saying whether one does. ``"rays_render"`` hands over, in the same place, the target-tap
token of a *rendering* of the target view instead: the sources' pixels forward-warped into
the target camera by their 3DFM depth (holes filled by the nearest pixel), encoded by the 3DFM
after the sources as if it were a photograph, so the token already lives in the target's own
view; the flag becomes the patch's coverage by warped pixels. The per-token features are computed outside the DiT (:mod:`z3d.geometry.rays`,
:meth:`z3d.model.Z3DModel.camera_geometry`); the DiT only embeds them.

Width = token dim (DECISIONS §9): a narrower DiT cannot fit the velocity of 2048-d tokens.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from z3d.diffusion.pose_encoder import PoseEncoder, PoseEncoderConfig
from z3d.diffusion.schedules import velocity_from_x0
from z3d.geometry.rays import PLUCKER_DIM, prior_dim
from z3d.layers.adaln import AdaLNModulation, gate, modulate
from z3d.layers.attention import Attention
from z3d.layers.cross_attention import CrossAttention, CrossAttentionKV
from z3d.layers.mlp import Mlp
from z3d.layers.rope import RotaryEmbedding2D
from z3d.utils.shapes import check_shapes

CameraConditioning = Literal["pose12", "rays", "rays_prior", "rays_warp", "rays_render"]
CAMERA_CONDITIONINGS: tuple[str, ...] = ("pose12", "rays", "rays_prior", "rays_warp", "rays_render")
# The conditionings that hand every target token a token of its own view to start from.
TOKEN_CONDITIONINGS: tuple[str, ...] = ("rays_warp", "rays_render")


@dataclass(frozen=True, kw_only=True)
class DiTConfig:
    """Architecture of the Z3D denoiser.

    Attributes:
        width: model width ``D``; equals the token dim for Z3D (DECISIONS §9).
        depth: number of DiT blocks (the final layer comes on top).
        num_heads: attention heads (self- and cross-attention).
        mlp_ratio: MLP hidden width / ``width``.
        token_dim: channels ``C`` of the diffused tokens (``None``: ``width``).
        num_taps: number of source taps ``L`` (the DPT taps of the backbone).
        tap_dim: channels of each source tap (``None``: ``width``).
        max_views: size of the learned source-view embedding table.
        qk_norm: per-head LayerNorm on queries and keys (SD3's QK-norm; stabilises bf16 at width 2048).
        cross_attn_modulation: ``"none"``: the cross-attention branch is LayerNorm ->
            cross-attn with a zero-initialised output projection (PixArt-style; DECISIONS §9's
            ≈22·D² per block); ``"adaln_zero"``: it gets its own shift/scale/gate as well.
        use_rope: 2D RoPE over each target view's patch grid in self-attention.
        use_abs_pos: add the fixed 2D sin-cos embedding to the target tokens.
        source_pos_embed: add the same sin-cos embedding (of the source grid) to the sources.
        rope_theta: RoPE base frequency (VGGT uses 100).
        frequency_embedding_size: sinusoid width of the timestep embedder (DiT: 256).
        time_scale: the network sees ``time_scale·σ`` (diffusers' timesteps: 1000·σ).
        norm_eps: epsilon of all layer norms.
        activation_checkpointing: recompute each block in backward (only when grad is on).
        pose_encoder: the pose encoder; its output width is ``width``.
        camera_conditioning: ``"pose12"`` (the paper: adaLN only), ``"rays"`` (+ per-token
            Plücker rays of targets and sources), ``"rays_prior"`` (+ the reprojected source
            depth per target token), ``"rays_warp"`` (+ the warped source token),
            ``"rays_render"`` (+ the token of the rendered target view); see the module docstring.
        prior_cells: cells per patch side of the reprojected-depth prior (``"rays_prior"``).
        prediction: what the final layer's output means. ``"velocity"`` (the paper): it is the
            velocity ``ε − x0``. ``"sample"``: it is the clean tokens ``x̂0``, turned into the
            velocity ``(x_σ − x̂0) / max(σ, sample_sigma_min)`` that ``forward`` returns, so the
            loss, the solvers and the decoded-depth loss are unchanged (x-prediction with the
            velocity loss: the loss is ``|x̂0 − x0|² / σ²``).
        sample_sigma_min: the floor on σ in that conversion (the loss weight is at most its
            inverse square).
        warp_residual: with ``"rays_warp"`` / ``"rays_render"`` and ``"sample"``: ``x̂0`` is the
            handed-over token (the warped source token where a source sees the patch, 0
            elsewhere; the rendered view's token everywhere) plus the output, so the
            zero-initialised model starts as that token and learns a correction.
        output_conv: add a 3×3 convolution over each target view's patch grid to the final
            layer's output (zero-initialised, so the model starts unchanged). It lets a patch's
            output see its neighbours' outputs: a per-token linear output decodes every patch on
            its own, which leaves offsets at patch borders where the signal is the pixels
            themselves (Depth Diffusion's depth patches).
    """

    width: int
    depth: int
    num_heads: int
    mlp_ratio: float = 4.0
    token_dim: int | None = None
    num_taps: int = 4
    tap_dim: int | None = None
    max_views: int = 16
    qk_norm: bool = True
    cross_attn_modulation: Literal["none", "adaln_zero"] = "none"
    use_rope: bool = True
    use_abs_pos: bool = True
    source_pos_embed: bool = True
    rope_theta: float = 100.0
    frequency_embedding_size: int = 256
    time_scale: float = 1000.0
    norm_eps: float = 1e-6
    activation_checkpointing: bool = False
    pose_encoder: PoseEncoderConfig = field(default_factory=PoseEncoderConfig)
    camera_conditioning: CameraConditioning = "pose12"
    prior_cells: int = 7
    prediction: Literal["velocity", "sample"] = "velocity"
    sample_sigma_min: float = 0.05
    warp_residual: bool = False
    output_conv: bool = False

    def __post_init__(self) -> None:
        for name in ("width", "depth", "num_heads", "num_taps", "max_views", "frequency_embedding_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"DiTConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.num_heads != 0:
            raise ValueError(f"DiTConfig.width={self.width} is not divisible by num_heads={self.num_heads}")
        if self.use_rope and (self.width // self.num_heads) % 4 != 0:
            head_dim = self.width // self.num_heads
            raise ValueError(f"DiTConfig: 2D RoPE needs head_dim % 4 == 0, got {head_dim}")
        if (self.use_abs_pos or self.source_pos_embed) and self.width % 4 != 0:
            raise ValueError(f"DiTConfig: the 2D sin-cos embedding needs width % 4 == 0, got {self.width}")
        if self.frequency_embedding_size % 2 != 0:
            raise ValueError("DiTConfig.frequency_embedding_size must be even")
        if self.cross_attn_modulation not in ("none", "adaln_zero"):
            raise ValueError(f"DiTConfig.cross_attn_modulation: unknown {self.cross_attn_modulation!r}")
        if self.camera_conditioning not in CAMERA_CONDITIONINGS:
            raise ValueError(
                f"DiTConfig.camera_conditioning: unknown {self.camera_conditioning!r} "
                f"(one of {', '.join(CAMERA_CONDITIONINGS)})"
            )
        if self.prior_cells < 1:
            raise ValueError(f"DiTConfig.prior_cells must be >= 1, got {self.prior_cells}")
        if self.prediction not in ("velocity", "sample"):
            raise ValueError(f"DiTConfig.prediction: unknown {self.prediction!r} (velocity or sample)")
        if not 0.0 < self.sample_sigma_min <= 1.0:
            raise ValueError(f"DiTConfig.sample_sigma_min must be in (0, 1], got {self.sample_sigma_min}")
        if self.warp_residual and (
            self.prediction != "sample" or self.camera_conditioning not in TOKEN_CONDITIONINGS
        ):
            raise ValueError(
                "DiTConfig.warp_residual needs prediction='sample' and camera_conditioning "
                f"in {TOKEN_CONDITIONINGS}, "
                f"got {self.prediction!r} and {self.camera_conditioning!r}"
            )

    @property
    def in_dim(self) -> int:
        """Channels of the diffused tokens."""
        return self.width if self.token_dim is None else self.token_dim

    @property
    def source_dim(self) -> int:
        """Channels of each source tap."""
        return self.width if self.tap_dim is None else self.tap_dim

    @property
    def target_geometry_dim(self) -> int:
        """Per-token camera features of a target token (0: none, the paper's ``pose12``)."""
        if self.camera_conditioning == "rays":
            return PLUCKER_DIM
        if self.camera_conditioning == "rays_prior":
            return PLUCKER_DIM + prior_dim(self.prior_cells)
        if self.camera_conditioning in TOKEN_CONDITIONINGS:  # + the handed-over token and its flag
            return PLUCKER_DIM + prior_dim(self.prior_cells) + self.in_dim + 1
        return 0

    @property
    def warped_token_slice(self) -> slice:
        """Where the handed-over token (``"rays_warp"``, ``"rays_render"``) sits in a target token's features.

        :meth:`z3d.model.Z3DModel.camera_geometry` lays them out as rays, prior, token (the
        warped source token, 0 where no source sees the patch; or the rendered view's), flag.
        """
        if self.camera_conditioning not in TOKEN_CONDITIONINGS:
            raise ValueError(
                f"DiTConfig.warped_token_slice: no warped token with {self.camera_conditioning!r}"
            )
        return slice(self.target_geometry_dim - self.in_dim - 1, self.target_geometry_dim - 1)

    @property
    def source_geometry_dim(self) -> int:
        """Per-token camera features of a source token (0: none)."""
        return 0 if self.camera_conditioning == "pose12" else PLUCKER_DIM


def dit_vggt_1b() -> DiTConfig:
    """Full-size Z3D denoiser on VGGT-1B tokens: width 2048, 12 blocks, 16 heads (DECISIONS §9)."""
    return DiTConfig(width=2048, depth=12, num_heads=16, token_dim=2048, num_taps=4, tap_dim=2048)


def dit_tiny(width: int = 32, *, depth: int = 2, num_heads: int = 2, tap_dim: int | None = None) -> DiTConfig:
    """Toy-size denoiser for tests and the toy world (width = the toy backbone's token dim)."""
    return DiTConfig(width=width, depth=depth, num_heads=num_heads, token_dim=width, tap_dim=tap_dim)


DIT_PRESETS = {"vggt_1b": dit_vggt_1b, "tiny": dit_tiny}


@dataclass(frozen=True, kw_only=True)
class ContextCache:
    """Cross-attention keys/values of every block and of the final layer, for one batch of sources.

    Source tokens do not change across the sampling steps, so they are embedded and
    projected once per sample (:meth:`DiT.precompute_context`) instead of once per step.

    Shapes:
        each layer's keys/values ``[B, heads, M, head_dim]``, ``M`` = taps x source views x P_src.
    """

    layers: tuple[CrossAttentionKV, ...]

    @property
    def batch_size(self) -> int:
        return self.layers[0].keys.shape[0]

    def repeat_batch(self, repeats: int) -> ContextCache:
        """Repeat every sample ``repeats`` times (several noise samples per scene)."""
        return ContextCache(layers=tuple(kv.repeat_batch(repeats) for kv in self.layers))


def timestep_embedding(t: torch.Tensor, dim: int, *, max_period: float = 10000.0) -> torch.Tensor:
    """DiT's sinusoidal embedding of (fractional) timesteps, ``[cos, sin]`` order.

    Shapes:
        t ``[B]`` -> ``[B, dim]`` (float32).
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]  # (B, half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)  # (B, dim)


class TimestepEmbedder(nn.Module):
    """Sinusoid of ``time_scale·σ`` -> ``Linear -> SiLU -> Linear`` (DiT step 1).

    Shapes:
        t ``[B]`` (σ in [0, 1]) -> ``[B, D]``.
    """

    def __init__(self, width: int, *, frequency_embedding_size: int, time_scale: float) -> None:
        super().__init__()
        self.frequency_embedding_size = frequency_embedding_size
        self.time_scale = time_scale
        self.mlp = nn.Sequential(
            nn.Linear(frequency_embedding_size, width), nn.SiLU(), nn.Linear(width, width)
        )

    def reset_parameters(self) -> None:
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                nn.init.normal_(layer.weight, std=0.02)  # DiT's timestep-MLP init
                nn.init.zeros_(layer.bias)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_embedding(self.time_scale * t, self.frequency_embedding_size))


def sincos_pos_embed_2d(h: int, w: int, dim: int, *, device: torch.device | None = None) -> torch.Tensor:
    """Fixed 2D sin-cos position embedding (MAE/DiT) of an ``h x w`` patch grid, any aspect ratio.

    As in DiT, the first half of the channels encodes the column, the second the row; each
    half is ``[sin(pos·ω), cos(pos·ω)]`` with ``ω_i = 10000^(-i / (dim/4))``.

    Shapes:
        -> ``[h*w, dim]`` (float32), row-major over the grid.
    """
    omega = 1.0 / 10000 ** (torch.arange(dim // 4, device=device, dtype=torch.float64) / (dim // 4))
    rows, cols = torch.meshgrid(
        torch.arange(h, device=device, dtype=torch.float64),
        torch.arange(w, device=device, dtype=torch.float64),
        indexing="ij",
    )
    parts = []
    for coord in (cols.reshape(-1), rows.reshape(-1)):
        angles = coord[:, None] * omega[None]  # (h*w, dim/4)
        parts += [torch.sin(angles), torch.cos(angles)]
    return torch.cat(parts, dim=-1).float()  # (h*w, dim)


def grid_positions(
    grid: tuple[int, int], *, num_views: int, device: torch.device | None = None
) -> torch.Tensor:
    """RoPE positions (row, col) of every target token, each view on its own patch grid.

    Shapes:
        -> ``[1, S*h*w, 2]`` int64, view-major then row-major (broadcasts over the batch).
    """
    h, w = grid
    rows, cols = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    pos = torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=-1)  # (h*w, 2)
    return pos.repeat(num_views, 1)[None]  # (1, S*h*w, 2)


class CrossAttentionBranch(nn.Module):
    """Norm -> cross-attention to the sources; adaLN-Zero modulated or plain (see DiTConfig)."""

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.is_modulated = config.cross_attn_modulation == "adaln_zero"
        self.norm = nn.LayerNorm(config.width, elementwise_affine=not self.is_modulated, eps=config.norm_eps)
        self.attn = CrossAttention(
            config.width, num_heads=config.num_heads, qk_norm=config.qk_norm, norm_eps=config.norm_eps
        )

    @property
    def num_chunks(self) -> int:
        return 3 if self.is_modulated else 0

    def reset_parameters(self) -> None:
        if not self.is_modulated:
            # No gate here, so the output projection starts at zero instead: the branch is
            # the identity at init, like every adaLN-Zero branch.
            nn.init.zeros_(self.attn.proj.weight)
            nn.init.zeros_(self.attn.proj.bias)

    def forward(self, x: torch.Tensor, mod: tuple[torch.Tensor, ...], kv: CrossAttentionKV) -> torch.Tensor:
        """Residual update of ``x [B, S, P, D]``; ``mod`` = (shift, scale, gate) when modulated."""
        batch, num_views, num_tokens, width = x.shape
        h = self.norm(x)
        if self.is_modulated:
            h = modulate(h, mod[0], mod[1])
        h = self.attn(h.reshape(batch, num_views * num_tokens, width), kv=kv)  # (B, S*P, D)
        h = h.reshape(batch, num_views, num_tokens, width)  # (B, S, P, D)
        return x + (gate(h, mod[2]) if self.is_modulated else h)


class DiTBlock(nn.Module):
    """adaLN-Zero self-attention (joint over all target views) + cross-attention + MLP.

    Shapes:
        x ``[B, S, P, D]``, c ``[B, S, D]`` (one conditioning vector per target view).
    """

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        width = config.width
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=config.norm_eps)
        rope = RotaryEmbedding2D(base=config.rope_theta) if config.use_rope else None
        self.attn = Attention(
            width, config.num_heads, qk_norm=config.qk_norm, norm_eps=config.norm_eps, rope=rope
        )
        self.cross = CrossAttentionBranch(config)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=config.norm_eps)
        self.mlp = Mlp(width, int(width * config.mlp_ratio))
        self.adaLN_modulation = AdaLNModulation(width, num_chunks=6 + self.cross.num_chunks)

    def reset_parameters(self) -> None:
        self.adaLN_modulation.reset_parameters()
        self.cross.reset_parameters()

    def forward(
        self, x: torch.Tensor, c: torch.Tensor, pos: torch.Tensor | None, kv: CrossAttentionKV
    ) -> torch.Tensor:
        batch, num_views, num_tokens, width = x.shape
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp, *mod_ca = self.adaLN_modulation(c)
        h = modulate(self.norm1(x), shift_msa, scale_msa).reshape(batch, num_views * num_tokens, width)
        h = self.attn(h, pos).reshape(batch, num_views, num_tokens, width)  # (B, S, P, D)
        x = x + gate(h, gate_msa)
        x = self.cross(x, tuple(mod_ca), kv)
        return x + gate(self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp)), gate_mlp)


class FinalLayer(nn.Module):
    """adaLN-Zero cross-attention + MLP, then adaLN + a zero-initialised linear to ``C``.

    Shapes:
        x ``[B, S, P, D]``, c ``[B, S, D]`` -> ``[B, S, P, C]``.
    """

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        width = config.width
        self.cross = CrossAttentionBranch(config)
        self.norm_mlp = nn.LayerNorm(width, elementwise_affine=False, eps=config.norm_eps)
        self.mlp = Mlp(width, int(width * config.mlp_ratio))
        self.norm_out = nn.LayerNorm(width, elementwise_affine=False, eps=config.norm_eps)
        self.linear = nn.Linear(width, config.in_dim)
        self.adaLN_modulation = AdaLNModulation(width, num_chunks=5 + self.cross.num_chunks)

    def reset_parameters(self) -> None:
        self.adaLN_modulation.reset_parameters()
        self.cross.reset_parameters()
        # DiT zero-inits the output projection: the initial velocity prediction is exactly 0.
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, kv: CrossAttentionKV) -> torch.Tensor:
        shift_mlp, scale_mlp, gate_mlp, shift_out, scale_out, *mod_ca = self.adaLN_modulation(c)
        x = self.cross(x, tuple(mod_ca), kv)
        x = x + gate(self.mlp(modulate(self.norm_mlp(x), shift_mlp, scale_mlp)), gate_mlp)
        return self.linear(modulate(self.norm_out(x), shift_out, scale_out))


class SourceEmbedder(nn.Module):
    """Source tokens of all taps -> one context sequence at the DiT width.

    Each tap gets its own LayerNorm + linear projection (taps have different statistics),
    then a learned tap embedding and a learned source-view embedding are added (and,
    optionally, the sin-cos embedding of the source patch grid), so the cross-attention can
    tell taps, views and positions apart. The sequences are concatenated tap-major.

    Shapes:
        sources ``L x [B, S_src, P_src, C_tap]`` -> ``[B, L * S_src * P_src, D]``.
    """

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.config = config
        self.norms = nn.ModuleList(
            nn.LayerNorm(config.source_dim, eps=config.norm_eps) for _ in range(config.num_taps)
        )
        self.projs = nn.ModuleList(nn.Linear(config.source_dim, config.width) for _ in range(config.num_taps))
        self.tap_embed = nn.Parameter(torch.zeros(config.num_taps, config.width))
        self.view_embed = nn.Parameter(torch.zeros(config.max_views, config.width))

    def reset_parameters(self) -> None:
        nn.init.normal_(self.tap_embed, std=0.02)
        nn.init.normal_(self.view_embed, std=0.02)

    def forward(self, sources: Sequence[torch.Tensor], source_grid: tuple[int, int]) -> torch.Tensor:
        cfg = self.config
        if len(sources) != cfg.num_taps:
            raise ValueError(f"sources: expected DiTConfig.num_taps={cfg.num_taps} taps, got {len(sources)}")
        spec = f"B S_src P_src {cfg.source_dim}"
        dims = check_shapes(**{f"sources[{i}]": (s, spec) for i, s in enumerate(sources)})
        num_views, num_tokens = sources[0].shape[1], sources[0].shape[2]
        if num_views > cfg.max_views:
            raise ValueError(f"sources: {num_views} source views exceed DiTConfig.max_views={cfg.max_views}")
        if dims and source_grid[0] * source_grid[1] != num_tokens:
            raise ValueError(f"source_grid: {source_grid} does not match P_src={num_tokens} source tokens")
        extra = self.view_embed[:num_views, None]  # (S_src, 1, D)
        if cfg.source_pos_embed:
            pos = sincos_pos_embed_2d(*source_grid, cfg.width, device=extra.device)  # (P_src, D)
            extra = extra + pos.to(extra.dtype)  # (S_src, P_src, D)
        parts = []
        for tap_idx, tokens in enumerate(sources):
            h = self.projs[tap_idx](self.norms[tap_idx](tokens)) + self.tap_embed[tap_idx] + extra
            parts.append(h.flatten(1, 2))  # (B, S_src*P_src, D)
        return torch.cat(parts, dim=1)  # (B, L*S_src*P_src, D)


class DiT(nn.Module):
    """Z3D's denoiser: predicts the flow velocity ``ε − x0`` of the target tokens.

    Args:
        config: the architecture.

    Shapes:
        x_t ``[B, S_tgt, P, C]`` (``P = h·w``), t ``[B]``, pose12 ``[B, S_tgt, 12]``,
        sources ``L x [B, S_src, P_src, C_tap]`` -> velocity ``[B, S_tgt, P, C]``.
    """

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.config = config
        self.x_embed = nn.Linear(config.in_dim, config.width)
        self.t_embedder = TimestepEmbedder(
            config.width,
            frequency_embedding_size=config.frequency_embedding_size,
            time_scale=config.time_scale,
        )
        self.pose_encoder = PoseEncoder(config.pose_encoder, out_dim=config.width)
        self.source_embedder = SourceEmbedder(config)
        if config.target_geometry_dim:
            self.target_geometry_embed = Mlp(config.target_geometry_dim, config.width, config.width)
        if config.source_geometry_dim:
            self.source_geometry_embed = Mlp(config.source_geometry_dim, config.width, config.width)
        self.blocks = nn.ModuleList(DiTBlock(config) for _ in range(config.depth))
        self.final_layer = FinalLayer(config)
        if config.output_conv:
            self.output_conv = nn.Conv2d(config.in_dim, config.in_dim, kernel_size=3, padding=1)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT's init: Xavier-uniform linears, N(0, 0.02) embeddings, adaLN and output zeroed."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        # Then the special inits: N(0, 0.02) embeddings, zeroed adaLN and output layers.
        self.t_embedder.reset_parameters()
        self.pose_encoder.reset_parameters()
        self.source_embedder.reset_parameters()
        for block in self.blocks:
            block.reset_parameters()
        self.final_layer.reset_parameters()
        if self.config.output_conv:
            nn.init.zeros_(self.output_conv.weight)
            nn.init.zeros_(self.output_conv.bias)

    def _convolve_output(self, out: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """``out`` plus the output convolution over each view's patch grid.

        Shapes:
            out ``[B, S, P, C]`` (row-major over ``grid``) -> ``[B, S, P, C]``.
        """
        batch, num_views, num_tokens, channels = out.shape
        maps = out.reshape(batch * num_views, *grid, channels).permute(0, 3, 1, 2)  # (B·S, C, h, w)
        mixed = self.output_conv(maps).permute(0, 2, 3, 1).reshape(out.shape)  # (B, S, P, C)
        return out + mixed

    def precompute_context(
        self,
        sources: Sequence[torch.Tensor],
        *,
        source_grid: tuple[int, int],
        source_geometry: torch.Tensor | None = None,
    ) -> ContextCache:
        """Embed the sources and project the cross-attention keys/values of every layer, once.

        Args:
            sources: the source tokens of every tap (clean; fixed during sampling).
            source_grid: the source views' patch grid ``(h_src, w_src)``.
            source_geometry: per-token camera features of the sources (ray conditionings).

        Returns:
            The cache to pass as ``forward(..., context=cache)``.

        Shapes:
            sources ``L x [B, S_src, P_src, C_tap]``, source_geometry ``[B, S_src, P_src, G_src]``
            -> per layer ``[B, heads, L*S_src*P_src, head_dim]``.
        """
        context = self.source_embedder(sources, source_grid)  # (B, M, D)
        cfg = self.config
        if cfg.source_geometry_dim:
            if source_geometry is None:
                raise ValueError(
                    f"source_geometry: required by camera_conditioning={cfg.camera_conditioning!r}"
                )
            check_shapes(
                source_geometry=(source_geometry, f"B S_src P_src {cfg.source_geometry_dim}"),
                source0=(sources[0], "B S_src P_src C"),
            )
            geo = self.source_geometry_embed(source_geometry.to(context.dtype))  # (B, S_src, P_src, D)
            geo = geo.flatten(1, 2)  # (B, S_src*P_src, D)
            context = context + geo.repeat(1, cfg.num_taps, 1)  # the same ray for every tap (tap-major)
        layers = [block.cross.attn.project_context(context) for block in self.blocks]
        layers.append(self.final_layer.cross.attn.project_context(context))
        return ContextCache(layers=tuple(layers))

    def forward(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        pose12: torch.Tensor,
        *,
        grid: tuple[int, int],
        sources: Sequence[torch.Tensor] | None = None,
        source_grid: tuple[int, int] | None = None,
        context: ContextCache | None = None,
        target_geometry: torch.Tensor | None = None,
        source_geometry: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predict the flow velocity of the noisy target tokens.

        Args:
            x_t: noisy (standardised) target tokens, view-major, row-major over the patch grid.
            t: noise level σ in [0, 1] per sample (σ = 1 is pure noise).
            pose12: relative pose of every target view to source 0 (DECISIONS §4).
            grid: the target views' patch grid ``(h, w)``; ``P`` must equal ``h·w``.
            sources: the source tokens of all taps; or pass ``context`` instead.
            source_grid: the source patch grid (default: ``grid``), used with ``sources``.
            context: keys/values from :meth:`precompute_context` (the sampling cache).
            target_geometry: per-token camera features of the targets (ray conditionings).
            source_geometry: per-token camera features of the sources, used with ``sources``.

        Returns:
            The velocity ``ε − x0`` predicted for every target token.

        Shapes:
            x_t ``[B, S_tgt, P, C]``, t ``[B]``, pose12 ``[B, S_tgt, 12]``,
            target_geometry ``[B, S_tgt, P, G_tgt]`` -> ``[B, S_tgt, P, C]``.
        """
        cfg = self.config
        check_shapes(x_t=(x_t, f"B S P {cfg.in_dim}"), t=(t, "B"), pose12=(pose12, "B S 12"))
        batch, num_views, num_tokens, _ = x_t.shape
        if grid[0] * grid[1] != num_tokens:
            raise ValueError(f"grid: {tuple(grid)} does not match P={num_tokens} tokens per target view")
        if (sources is None) == (context is None):
            raise ValueError("DiT.forward: pass exactly one of sources= and context=")
        if context is None:
            source_grid = tuple(grid) if source_grid is None else source_grid
            context = self.precompute_context(
                sources, source_grid=source_grid, source_geometry=source_geometry
            )
        if len(context.layers) != cfg.depth + 1:
            raise ValueError(
                f"context: {len(context.layers)} layers of keys/values, expected depth + 1 = {cfg.depth + 1}"
            )
        if context.batch_size != batch:
            raise ValueError(f"context: batch size {context.batch_size} does not match x_t's B={batch}")
        x = self.x_embed(x_t)  # (B, S_tgt, P, D)
        if cfg.target_geometry_dim:
            if target_geometry is None:
                raise ValueError(
                    f"target_geometry: required by camera_conditioning={cfg.camera_conditioning!r}"
                )
            check_shapes(
                target_geometry=(
                    target_geometry,
                    f"{batch} {num_views} {num_tokens} {cfg.target_geometry_dim}",
                )
            )
            x = x + self.target_geometry_embed(target_geometry.to(x.dtype))  # (B, S_tgt, P, D)
        if cfg.use_abs_pos:
            x = x + sincos_pos_embed_2d(*grid, cfg.width, device=x.device).to(x.dtype)
        c = self.t_embedder(t)[:, None] + self.pose_encoder(pose12)  # (B, S_tgt, D): one per target view
        pos = grid_positions(grid, num_views=num_views, device=x.device) if cfg.use_rope else None
        for block, kv in zip(self.blocks, context.layers[:-1], strict=True):
            if cfg.activation_checkpointing and torch.is_grad_enabled():
                x = checkpoint(block, x, c, pos, kv, use_reentrant=False)
            else:
                x = block(x, c, pos, kv)
        out = self.final_layer(x, c, context.layers[-1])  # (B, S_tgt, P, C)
        if cfg.output_conv:
            out = self._convolve_output(out, tuple(grid))
        if cfg.prediction == "velocity":
            return out
        x0 = out + target_geometry[..., cfg.warped_token_slice].to(out.dtype) if cfg.warp_residual else out
        return velocity_from_x0(x_t.to(out.dtype), x0, t.clamp_min(cfg.sample_sigma_min))
