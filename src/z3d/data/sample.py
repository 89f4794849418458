"""The one sample schema every z3d dataset yields: source views, target views and metadata.

A :class:`Views` holds ``S`` posed RGB-D views as torch tensors (STYLE.md "One sample
schema"); a :class:`Z3DSample` pairs the source views a model sees with the target views
whose depth it must synthesise. :func:`collate` stacks samples along a new leading batch
dimension ``B`` for a ``DataLoader``.

Conventions: ``images`` RGB in [0, 1]; ``depth`` z-depth in the scene's units (0 where
invalid); ``K`` in pixels (OpenCV, integer pixel centres); ``cam_from_world`` OpenCV world ->
camera; ``ldi`` the first L surfaces along each pixel ray (z-depth, 0 = no surface).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch
import torch.nn.functional as F

from z3d.geometry.cameras import mirror_cam_from_world, mirror_intrinsics
from z3d.utils.shapes import check_shapes


def _check_range(x: torch.Tensor, field: str, *, low: float, high: float = float("inf"), what: str) -> None:
    """Raise unless every entry is finite and in ``[low, high]``."""
    if x.numel() == 0:
        return
    lo, hi = torch.aminmax(x)
    if not (float(lo) >= low and float(hi) <= high and float(hi) < float("inf")):
        raise ValueError(f"{field}: {what} (min {float(lo):.4g}, max {float(hi):.4g})")


@dataclass(frozen=True, kw_only=True)
class Views:
    """A group of posed RGB-D views, unbatched ``[S, ...]`` or batched ``[B, S, ...]``.

    Shapes:
        images [(B,) S, 3, H, W] float in [0, 1]; depth [(B,) S, H, W] float;
        valid [(B,) S, H, W] bool; K [(B,) S, 3, 3]; cam_from_world [(B,) S, 4, 4];
        ldi [(B,) S, L, H, W] or None.
    """

    images: torch.Tensor
    depth: torch.Tensor
    valid: torch.Tensor
    K: torch.Tensor
    cam_from_world: torch.Tensor
    ldi: torch.Tensor | None = None

    @property
    def is_batched(self) -> bool:
        return self.images.ndim == 5

    @property
    def num_views(self) -> int:
        return int(self.images.shape[-4])

    def validate(self, *, name: str = "views") -> dict[str, int]:
        """Check keys, dtypes, value ranges and shape agreement; raises ValueError naming the field.

        Returns:
            The bound dimensions (``S``, ``H``, ``W``, and ``B`` / ``L`` when present).
        """
        lead = "B S" if self.is_batched else "S"
        dims = check_shapes(
            **{
                f"{name}.images": (self.images, f"{lead} 3 H W"),
                f"{name}.depth": (self.depth, f"{lead} H W"),
                f"{name}.valid": (self.valid, f"{lead} H W"),
                f"{name}.K": (self.K, f"{lead} 3 3"),
                f"{name}.cam_from_world": (self.cam_from_world, f"{lead} 4 4"),
                f"{name}.ldi": (self.ldi, f"{lead} L H W"),
            }
        )
        for key in ("images", "depth", "K", "cam_from_world", "ldi"):
            value = getattr(self, key)
            if value is not None and not value.is_floating_point():
                raise ValueError(f"{name}.{key}: expected a floating dtype, got {value.dtype}")
        if self.valid.dtype != torch.bool:
            raise ValueError(f"{name}.valid: expected dtype torch.bool, got {self.valid.dtype}")
        # One min/max pass per array: NaN propagates through both, so it fails these checks too.
        _check_range(self.images, f"{name}.images", low=0.0, high=1.0, what="values must lie in [0, 1]")
        _check_range(self.depth, f"{name}.depth", low=0.0, what="must be finite and >= 0 (invalid = 0)")
        if self.ldi is not None:
            _check_range(self.ldi, f"{name}.ldi", low=0.0, what="must be finite and >= 0 (no surface = 0)")
        for key in ("K", "cam_from_world"):
            if not bool(torch.isfinite(getattr(self, key)).all()):
                raise ValueError(f"{name}.{key}: contains non-finite values")
        if bool((self.valid & (self.depth <= 0)).any()):
            raise ValueError(f"{name}.valid: marks pixels whose depth is not positive")
        return dims


@dataclass(frozen=True, kw_only=True)
class Z3DSample:
    """Source views (the first one is the reference camera), target views and metadata.

    For a batched sample (from :func:`collate`) ``meta`` is a tuple of the per-item dicts.

    Shapes:
        sources: Views with S = S_src; targets: Views with S = S_tgt; both share H, W (and B).
    """

    sources: Views
    targets: Views
    meta: Mapping[str, Any] | tuple[Mapping[str, Any], ...] = field(default_factory=dict)

    @property
    def is_batched(self) -> bool:
        return self.sources.is_batched

    def validate(self) -> Z3DSample:
        """Validate both view groups and their agreement; returns ``self`` for chaining."""
        self.sources.validate(name="sources")
        self.targets.validate(name="targets")
        if self.sources.is_batched != self.targets.is_batched:
            raise ValueError("targets: batched and unbatched views mixed in one sample")
        src, tgt = self.sources.images.shape, self.targets.images.shape
        if src[-2:] != tgt[-2:] or (self.is_batched and src[0] != tgt[0]):
            raise ValueError(f"targets: images {tuple(tgt)} disagrees with sources {tuple(src)} (B, H, W)")
        if self.is_batched:
            if not isinstance(self.meta, tuple) or len(self.meta) != src[0]:
                raise ValueError(f"meta: a batched sample needs a tuple of {src[0]} dicts")
        elif not isinstance(self.meta, Mapping):
            raise ValueError(f"meta: expected a mapping, got {type(self.meta).__name__}")
        return self


def mirror_views(views: Views) -> Views:
    """The same views of the world mirrored across its x = 0 plane: every map flipped left to right.

    Cameras follow (:func:`z3d.geometry.cameras.mirror_cam_from_world`, ``mirror_intrinsics``),
    so the mirrored views are a consistent posed set, and mirroring twice gives the views back.

    Shapes:
        views: any :class:`Views` (unbatched or batched) -> the same shapes.
    """
    width = int(views.images.shape[-1])
    return replace(
        views,
        images=views.images.flip(-1),
        depth=views.depth.flip(-1),
        valid=views.valid.flip(-1),
        K=mirror_intrinsics(views.K, width),
        cam_from_world=mirror_cam_from_world(views.cam_from_world),
        ldi=None if views.ldi is None else views.ldi.flip(-1),
    )


def mirror_sample(sample: Z3DSample) -> Z3DSample:
    """:func:`mirror_views` of a sample's sources and targets (the same mirrored world)."""
    return replace(sample, sources=mirror_views(sample.sources), targets=mirror_views(sample.targets))


def _pad_layers(ldi: torch.Tensor, num_layers: int) -> torch.Tensor:
    """Zero-pad (0 = no surface) the layer axis of ``[S, L, H, W]`` to ``num_layers``."""
    return F.pad(ldi, (0, 0, 0, 0, 0, num_layers - ldi.shape[1]))


def stack_views(items: Sequence[Views], name: str = "views") -> Views:
    """Stack unbatched views along a new batch dimension; LDI only when every item has it.

    Raises:
        ValueError: items of different shapes (naming ``name`` and the field).

    Shapes:
        B items of [S, ...] -> [B, S, ...].
    """
    for key in ("images", "depth", "valid", "K", "cam_from_world"):
        shapes = {tuple(getattr(v, key).shape) for v in items}
        if len(shapes) > 1:
            raise ValueError(f"{name}.{key}: cannot batch samples of different shapes {sorted(shapes)}")
    ldi = None
    if all(v.ldi is not None for v in items):
        # Datasets in a mixture may store different numbers of layers: pad with "no surface".
        num_layers = max(v.ldi.shape[1] for v in items)  # type: ignore[union-attr]
        ldi = torch.stack([_pad_layers(v.ldi, num_layers) for v in items])  # type: ignore[arg-type]
    return Views(
        images=torch.stack([v.images for v in items]),  # [B, S, 3, H, W]
        depth=torch.stack([v.depth for v in items]),  # [B, S, H, W]
        valid=torch.stack([v.valid for v in items]),  # [B, S, H, W]
        K=torch.stack([v.K for v in items]),  # [B, S, 3, 3]
        cam_from_world=torch.stack([v.cam_from_world for v in items]),  # [B, S, 4, 4]
        ldi=ldi,  # [B, S, L, H, W] or None when any item lacks LDI
    )


def collate(samples: Sequence[Z3DSample]) -> Z3DSample:
    """Stack unbatched samples along a new batch dimension (a ``DataLoader`` ``collate_fn``).

    LDI is kept only when every sample has it, zero-padded to the largest layer count.

    Shapes:
        B samples with sources [S_src, ...], targets [S_tgt, ...] -> sources [B, S_src, ...],
        targets [B, S_tgt, ...].
    """
    if not samples:
        raise ValueError("samples: cannot collate an empty batch")
    if any(s.is_batched for s in samples):
        raise ValueError("samples: collate expects unbatched samples")
    return Z3DSample(
        sources=stack_views([s.sources for s in samples], "sources"),
        targets=stack_views([s.targets for s in samples], "targets"),
        meta=tuple(dict(s.meta) for s in samples),  # type: ignore[arg-type]
    )
