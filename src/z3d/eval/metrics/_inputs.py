"""Input handling shared by the metric modules: numpy/torch conversion, validity masks, medians.

Private to :mod:`z3d.eval.metrics`. All metrics compute in float64 on the input's device.
"""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = torch.Tensor | np.ndarray


def as_float64(x: ArrayLike, *, field: str) -> torch.Tensor:
    """Return ``x`` as a float64 torch tensor (numpy arrays are converted).

    Raises:
        ValueError: naming ``field`` if ``x`` is neither a tensor nor an array, or is not real.
    """
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{field}: expected a torch tensor or numpy array, got {type(x).__name__}")
    if x.is_complex() or x.dtype == torch.bool:
        raise ValueError(f"{field}: expected a real numeric dtype, got {x.dtype}")
    return x.to(torch.float64)


def as_bool_mask(mask: ArrayLike | None, shape: torch.Size, *, field: str = "mask") -> torch.Tensor | None:
    """Return ``mask`` as a bool tensor of exactly ``shape`` (``None`` passes through).

    Raises:
        ValueError: naming ``field`` on a non-bool dtype or a shape other than ``shape``.
    """
    if mask is None:
        return None
    if isinstance(mask, np.ndarray):
        mask = torch.from_numpy(np.ascontiguousarray(mask))
    if not isinstance(mask, torch.Tensor):
        raise ValueError(f"{field}: expected a bool tensor or array, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise ValueError(f"{field}: expected dtype bool, got {mask.dtype}")
    if mask.shape != shape:
        raise ValueError(f"{field}: expected shape {tuple(shape)}, got {tuple(mask.shape)}")
    return mask


def valid_pixels(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Pixels a metric is evaluated on: ``mask`` ∧ GT finite and > 0 ∧ prediction finite.

    GT depth 0, negative, NaN or inf is "no ground truth" (project convention). A non-finite
    prediction carries no value to score, so it is dropped too; a prediction of 0 or below is
    kept (and scored as the failure it is).

    Shapes:
        pred, gt: [..., H, W]; mask: [..., H, W] or None -> [..., H, W] bool.
    """
    valid = torch.isfinite(gt) & (gt > 0) & torch.isfinite(pred)
    return valid if mask is None else valid & mask


def require_nonempty(valid: torch.Tensor, *, field: str = "mask") -> None:
    """Raise ``ValueError`` if any image (the last two dims) has no valid pixel.

    Shapes:
        valid: [..., H, W] bool.
    """
    counts = valid.flatten(-2).sum(-1)  # [...]
    if bool((counts == 0).any()):
        first = tuple(int(i) for i in torch.nonzero(counts == 0)[0].tolist()) if counts.ndim else ()
        where = f" (image at batch index {first})" if first else ""
        raise ValueError(
            f"{field}: no valid pixels{where}: need GT depth finite and > 0, a finite prediction "
            "and mask True on at least one pixel"
        )


def median_1d(x: torch.Tensor) -> torch.Tensor:
    """The median of a non-empty 1-D tensor, averaging the two middle values for even length.

    (``torch.median`` returns the lower middle value; ``torch.quantile`` caps the input size.)
    """
    values = x.sort().values
    n = values.numel()
    return 0.5 * (values[(n - 1) // 2] + values[n // 2])
