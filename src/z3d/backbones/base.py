"""The backbone interface Z3D uses, shared by VGGT, WorldMirror and VGGT-Ω.

A 3D foundation model ("3DFM") here is anything that (1) encodes images into tokens at its
DPT taps, (2) decodes depth from (possibly predicted) patch tokens at those taps, and
(3) predicts cameras. Z3D diffuses the tokens of one tap (``target_tap``) of the target
views and decodes them with the frozen DPT head; how the other taps are filled is
DECISIONS §2 (``FillMode``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any, Literal, Protocol, TypeVar, runtime_checkable

import torch
from torch import nn

FillMode = Literal["replicate", "zeros", "source_mean"]
FILL_MODES: tuple[FillMode, ...] = ("replicate", "zeros", "source_mean")


@dataclass(frozen=True)
class BackboneTokens:
    """Tokens of a batch of image sequences at the DPT taps.

    Attributes:
        taps: one ``[B, S, P', C]`` tensor per DPT tap, special tokens included.
        tap_layers: the aggregator layer index of each tap.
        patch_start_idx: number of special tokens before the patches of each frame.
        grid: the patch grid ``(h, w)``; ``P' = patch_start_idx + h*w``.
        image_size: ``(H, W)`` pixels.
        special_tokens: the last layer's special tokens ``[B, S, patch_start_idx, C]``
            (the camera head reads these).
        all_layers: every layer's tokens, only when asked for.
    """

    taps: tuple[torch.Tensor, ...]
    tap_layers: tuple[int, ...]
    patch_start_idx: int
    grid: tuple[int, int]
    image_size: tuple[int, int]
    special_tokens: torch.Tensor
    all_layers: tuple[torch.Tensor, ...] | None = None

    def patch_taps(self) -> tuple[torch.Tensor, ...]:
        """Patch tokens only: one ``[B, S, h*w, C]`` tensor per tap."""
        return tuple(t[:, :, self.patch_start_idx :] for t in self.taps)


@dataclass(frozen=True)
class DepthPrediction:
    """Depth decoded by a backbone's DPT head: ``depth`` and ``conf`` are ``[B, S, H, W]``."""

    depth: torch.Tensor
    conf: torch.Tensor


@dataclass(frozen=True)
class CameraPrediction:
    """Cameras predicted by a backbone (frame 0 defines the world frame, scale is relative).

    Attributes:
        pose_enc: ``[B, S, 9]`` absT_quaR_FoV (camera-from-world, OpenCV).
        cam_from_world: ``[B, S, 4, 4]``.
        K: ``[B, S, 3, 3]`` pixels (VGGT convention: principal point at (W/2, H/2)).
    """

    pose_enc: torch.Tensor
    cam_from_world: torch.Tensor
    K: torch.Tensor


@runtime_checkable
class TokenBackbone(Protocol):
    """What Z3D needs from a frozen 3DFM."""

    @property
    def tap_layers(self) -> tuple[int, ...]: ...

    @property
    def target_tap(self) -> int: ...

    @property
    def token_dim(self) -> int: ...

    @property
    def patch_size(self) -> int: ...

    @property
    def patch_start_idx(self) -> int: ...

    def encode(self, images: torch.Tensor, *, return_all_layers: bool = False) -> BackboneTokens: ...

    def decode_depth(
        self, patch_taps: Sequence[torch.Tensor], *, grid: tuple[int, int]
    ) -> DepthPrediction: ...

    def predict_cameras(self, tokens: BackboneTokens) -> CameraPrediction: ...


class TokenLayout:
    """The :class:`TokenBackbone` properties, derived from a VGGT-family model's config.

    Mixed into VGGT, WorldMirror and VGGT-Ω, whose configs all carry ``out_indices``,
    ``target_tap`` and an ``aggregator`` config with ``token_dim`` and ``image_encoder.patch_size``;
    the token layout (``patch_start_idx``) comes from the aggregator module itself.
    """

    @property
    def tap_layers(self) -> tuple[int, ...]:
        return tuple(self.config.out_indices)

    @property
    def target_tap(self) -> int:
        return self.config.target_tap

    @property
    def token_dim(self) -> int:
        return self.config.aggregator.token_dim

    @property
    def patch_size(self) -> int:
        return self.config.aggregator.image_encoder.patch_size

    @property
    def patch_start_idx(self) -> int:
        return self.aggregator.patch_start_idx

    def _backbone_tokens(
        self,
        images: torch.Tensor,
        taps: tuple[torch.Tensor, ...],
        *,
        special_from: torch.Tensor,
        all_layers: tuple[torch.Tensor, ...] | None,
    ) -> BackboneTokens:
        """The tokens of ``images`` at the taps; ``special_from`` is the layer the camera head reads."""
        H, W = images.shape[-2:]
        ps = self.patch_size
        return BackboneTokens(
            taps=taps,
            tap_layers=self.tap_layers,
            patch_start_idx=self.patch_start_idx,
            grid=(H // ps, W // ps),
            image_size=(H, W),
            special_tokens=special_from[:, :, : self.patch_start_idx],
            all_layers=all_layers,
        )

    def _decode_depth_with(
        self,
        head: nn.Module | None,
        patch_taps: Sequence[torch.Tensor],
        *,
        grid: tuple[int, int],
        head_name: str,
    ) -> DepthPrediction:
        """Depth and confidence ``[B, S, H, W]`` from a DPT-style ``head`` run in fp32."""
        if head is None:
            raise ValueError(
                f"{type(self).__name__}.decode_depth: this model was built without a {head_name}"
            )
        depth, conf = head([t.float() for t in patch_taps], grid=grid)
        return DepthPrediction(depth=depth[..., 0], conf=conf)


def check_taps_and_heads(
    where: str,
    aggregator: Any,
    out_indices: Sequence[int],
    target_tap: int,
    *,
    dpt_heads: Mapping[str, Any],
    camera_head: Any,
) -> None:
    """Validate a VGGT-family model config: taps inside the trunk, heads that fit its tokens.

    Args:
        where: the config's name, for the messages (``"VGGTConfig"``).
        aggregator: the trunk's config (``depth``, ``token_dim``, ``image_encoder.patch_size``).
        out_indices: the tapped layers; ``target_tap`` a position among them.
        dpt_heads: field name -> DPT-style head config (``dim_in``, ``patch_size``,
            ``out_channels``), or None for a head left out.
        camera_head: the camera head's config (``dim_in``), or None.

    Raises:
        ValueError: naming the field that does not fit.
    """
    depth = aggregator.depth
    if not out_indices or any(not 0 <= i < depth for i in out_indices):
        raise ValueError(f"{where}.out_indices {out_indices} must lie in 0..{depth - 1}")
    if list(out_indices) != sorted(set(out_indices)):
        raise ValueError(f"{where}.out_indices {out_indices} must be strictly increasing")
    if not 0 <= target_tap < len(out_indices):
        raise ValueError(f"{where}.target_tap {target_tap} is not a position in out_indices")
    token_dim = aggregator.token_dim
    ps = aggregator.image_encoder.patch_size
    for name, head in dpt_heads.items():
        if head is None:
            continue
        if head.dim_in != token_dim:
            raise ValueError(f"{where}.{name}.dim_in {head.dim_in} != aggregator token_dim {token_dim}")
        if head.patch_size != ps:
            raise ValueError(f"{where}.{name}.patch_size {head.patch_size} != image encoder patch {ps}")
        if len(head.out_channels) != len(out_indices):
            raise ValueError(
                f"{where}.{name}: {len(head.out_channels)} out_channels for {len(out_indices)} taps"
            )
    if camera_head is not None and camera_head.dim_in != token_dim:
        raise ValueError(f"{where}.camera_head.dim_in {camera_head.dim_in} != token_dim {token_dim}")


def camera_prediction(pose_enc: torch.Tensor, image_size: tuple[int, int]) -> CameraPrediction:
    """Cameras from a ``[B, S, 9]`` pose encoding (VGGT's ``absT_quaR_FoV``) of ``(H, W)`` images."""
    from z3d.geometry.cameras import to_homogeneous
    from z3d.geometry.pose_encoding import pose_encoding_to_extri_intri

    cam_from_world, K = pose_encoding_to_extri_intri(pose_enc, image_size)
    return CameraPrediction(pose_enc=pose_enc, cam_from_world=to_homogeneous(cam_from_world), K=K)


def scaled_vggt_taps(depth: int) -> tuple[int, ...]:
    """VGGT-1B's four DPT taps (layers 4, 11, 17, 23 of 24) scaled to a ``depth``-layer aggregator."""
    return tuple(round(depth * f) - 1 for f in (5 / 24, 12 / 24, 18 / 24, 1.0))


ModelT = TypeVar("ModelT", bound=nn.Module)
ConfigT = TypeVar("ConfigT")


def build_model(
    model_class: Callable[[ConfigT], ModelT], config: ConfigT, *, device: torch.device | str | None = None
) -> ModelT:
    """``model_class(config)`` built under ``device``; under ``device="meta"`` it allocates nothing."""
    with torch.device(device) if device is not None else nullcontext():
        return model_class(config)


def fill_taps(
    available: Mapping[int, torch.Tensor],
    *,
    num_taps: int,
    fill: FillMode,
    source_taps: Sequence[torch.Tensor] | None = None,
) -> list[torch.Tensor]:
    """Complete a subset of patch-token taps to all ``num_taps`` DPT inputs (DECISIONS §2).

    Args:
        available: tap index (0-based position in the backbone's taps) -> patch tokens
            ``[B, S, P, C]``; at least one.
        num_taps: how many taps the DPT head consumes.
        fill: ``replicate`` copies the nearest available tap (ties go to the deeper one);
            ``zeros`` fills zeros; ``source_mean`` fills each missing tap with the mean over
            source views of that tap, broadcast to every target view.
        source_taps: per tap, source-view patch tokens ``[B, S_src, P, C]`` (``source_mean`` only).

    Returns:
        ``num_taps`` tensors ``[B, S, P, C]``.
    """
    if not available:
        raise ValueError("fill_taps: 'available' is empty; give at least one tap")
    bad = [k for k in available if not 0 <= k < num_taps]
    if bad:
        raise ValueError(f"fill_taps: tap indices {bad} are outside 0..{num_taps - 1}")
    if fill not in FILL_MODES:
        raise ValueError(f"fill_taps: fill must be one of {FILL_MODES}, got {fill!r}")
    ref = next(iter(available.values()))
    out: list[torch.Tensor] = []
    for k in range(num_taps):
        if k in available:
            out.append(available[k])
        elif fill == "replicate":
            nearest = min(available, key=lambda j: (abs(j - k), -j))
            out.append(available[nearest])
        elif fill == "zeros":
            out.append(torch.zeros_like(ref))
        else:
            if source_taps is None or len(source_taps) != num_taps:
                raise ValueError("fill_taps: fill='source_mean' needs source_taps, one per tap")
            mean = source_taps[k].mean(dim=1, keepdim=True)  # [B, 1, P, C]
            out.append(mean.expand_as(ref))
    return out
