"""Executable shape documentation.

Dimension legend used across z3d (docstrings and ``check_shapes`` specs):

    B  batch            S  views per sample     P  tokens per view
    C  channels         D  model width          H, W  pixels
    h, w  patch grid    Q  query points         L  layers / taps

Diffusion time is ``t`` with shape ``(B,)``. A spec is a space-separated string of
dimension names or integers, e.g. ``"B S 3 H W"``; ``"..."`` at the front matches any
leading dimensions. Names bind across all tensors of one call, so
``check_shapes(images="B S 3 H W", depth="B S H W")`` also checks that the two agree.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

import torch

_ENABLED = os.environ.get("Z3D_CHECK_SHAPES", "1") != "0"


def set_shape_checks(enabled: bool) -> None:
    """Switch ``check_shapes`` on or off at run time (it is on by default)."""
    global _ENABLED
    _ENABLED = bool(enabled)


@contextmanager
def shape_checks(enabled: bool):
    """Context manager form of :func:`set_shape_checks`."""
    global _ENABLED
    old = _ENABLED
    _ENABLED = bool(enabled)
    try:
        yield
    finally:
        _ENABLED = old


def check_shapes(**specs: tuple[torch.Tensor | None, str] | str) -> dict[str, int]:
    """Check tensors against named-dimension specs and return the bound dimensions.

    Call as ``check_shapes(images=(images, "B S 3 H W"), depth=(depth, "B S H W"))``.
    ``None`` tensors are skipped (optional fields).

    Returns:
        The mapping from dimension name to size (empty when checks are disabled).

    Raises:
        ValueError: naming the field, its shape and the spec, when a rank or a size disagrees.
    """
    bound: dict[str, int] = {}
    if not _ENABLED:
        return bound
    for field, value in specs.items():
        if not isinstance(value, tuple) or len(value) != 2:
            raise TypeError(f"check_shapes: pass {field}=(tensor, 'spec')")
        tensor, spec = value
        if tensor is None:
            continue
        if not hasattr(tensor, "shape"):
            raise ValueError(f"{field}: expected a tensor with shape {spec!r}, got {type(tensor).__name__}")
        dims = spec.split()
        shape = tuple(tensor.shape)
        if dims and dims[0] == "...":
            dims = dims[1:]
            if len(shape) < len(dims):
                raise ValueError(f"{field}: expected at least {len(dims)} dims ({spec!r}), got shape {shape}")
            shape = shape[len(shape) - len(dims) :]
        elif len(shape) != len(dims):
            raise ValueError(
                f"{field}: expected {len(dims)} dims ({spec!r}), got shape {tuple(tensor.shape)}"
            )
        for name, size in zip(dims, shape):
            if name.isdigit():
                if int(name) != size:
                    raise ValueError(
                        f"{field}: expected size {name} for a dim of {spec!r}, got {tuple(tensor.shape)}"
                    )
            elif name == "_":
                continue
            elif name in bound and bound[name] != size:
                raise ValueError(
                    f"{field}: dim {name}={size} (shape {tuple(tensor.shape)}, spec {spec!r}) disagrees with "
                    f"{name}={bound[name]} bound by an earlier field"
                )
            else:
                bound[name] = size
    return bound
