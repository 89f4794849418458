"""Image preprocessing equivalent to VGGT's official loader (shared/spec/VGGT.md §2).

* ``crop`` (default): width -> ``target_size``, height -> ``round(h * target / w / 14) * 14``
  (Python's half-to-even round), PIL bicubic; heights above ``target_size`` are
  centre-cropped.
* ``pad``: the long side -> ``target_size``, the short side rounded to a multiple of 14,
  then padded with white (1.0) to a square, centred (top/left get the floor half).
* Mixed shapes are padded (white, centred) to the largest H and W.

RGBA images are composited onto white first. Output is float in [0, 1], ``[N, 3, H, W]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

PreprocessMode = Literal["crop", "pad"]


def _open_rgb(path: str | Path) -> Image.Image:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image file not found")
    try:
        img = Image.open(path)
        img.load()
    except Exception as err:
        raise ValueError(f"{path}: cannot read image ({type(err).__name__}: {err})") from err
    return _as_rgb(img)


_SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N")


def to_rgb(img: Image.Image) -> Image.Image:
    """8-bit RGB of any image: RGBA over white, high-bit-depth grey by its real range.

    PIL's own ``convert("RGB")`` clips 16-bit and 32-bit grey to 255 (a white image): here a
    16-bit image (and a 32-bit integer one whose values fit 16 bits) maps 0..65535 to 0..255
    and a float one must lie in [0, 1]; anything else is refused.

    Raises:
        ValueError: a grey image whose values have no known range.
    """
    if img.mode in _SIXTEEN_BIT_MODES or img.mode in ("I", "F"):
        arr = np.asarray(img, dtype=np.float64)
        lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
        top = 1.0 if img.mode == "F" else 65535.0
        if not (np.isfinite(arr).all() and lo >= 0.0 and hi <= top):
            raise ValueError(
                f"image mode {img.mode}: values in [{lo:g}, {hi:g}] are outside [0, {top:g}] "
                "(save it as 8-bit or 16-bit grey, or RGB)"
            )
        grey = np.round(arr * (255.0 / top)).astype(np.uint8)  # [H, W]
        return Image.fromarray(grey).convert("RGB")
    return _as_rgb(img)


def _as_rgb(img: Image.Image) -> Image.Image:
    """RGB, with RGBA composited onto an opaque white background first."""
    if img.mode in _SIXTEEN_BIT_MODES or img.mode in ("I", "F"):
        return to_rgb(img)
    if img.mode == "RGBA":
        background = Image.new("RGBA", img.size, (255, 255, 255, 255))
        img = Image.alpha_composite(background, img)
    return img.convert("RGB")


def _to_tensor(img: Image.Image) -> torch.Tensor:
    arr = np.asarray(img, dtype=np.uint8)  # [H, W, 3]
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).float() / 255.0  # [3, H, W]


def resize_for_vggt(
    img: Image.Image, *, mode: PreprocessMode = "crop", target_size: int = 518, patch_size: int = 14
) -> torch.Tensor:
    """One PIL RGB image -> ``[3, H, W]`` float tensor sized as VGGT's loader does."""
    if mode not in ("crop", "pad"):
        raise ValueError(f"preprocess: mode must be 'crop' or 'pad', got {mode!r}")
    width, height = img.size
    if width < 1 or height < 1:
        raise ValueError(f"preprocess: empty image of size {width}x{height}")
    if mode == "pad":
        if width >= height:
            new_w, new_h = target_size, round(height * (target_size / width) / patch_size) * patch_size
        else:
            new_h, new_w = target_size, round(width * (target_size / height) / patch_size) * patch_size
    else:
        new_w, new_h = target_size, round(height * (target_size / width) / patch_size) * patch_size
    new_w, new_h = max(new_w, patch_size), max(new_h, patch_size)
    x = _to_tensor(img.resize((new_w, new_h), Image.Resampling.BICUBIC))  # [3, new_h, new_w]
    if mode == "crop" and new_h > target_size:
        start = (new_h - target_size) // 2
        x = x[:, start : start + target_size]
    if mode == "pad":
        pad_h, pad_w = target_size - x.shape[1], target_size - x.shape[2]
        if pad_h > 0 or pad_w > 0:
            top, left = pad_h // 2, pad_w // 2
            x = F.pad(x, (left, pad_w - left, top, pad_h - top), value=1.0)
    return x


def preprocess_images(
    images: Sequence[str | Path | Image.Image],
    *,
    mode: PreprocessMode = "crop",
    target_size: int = 518,
    patch_size: int = 14,
) -> torch.Tensor:
    """Load (if paths) and preprocess images for a VGGT-family backbone.

    Args:
        images: file paths or PIL images.
        mode: ``crop`` or ``pad`` (see module docstring).
        target_size: 518 for VGGT-1B; the toy backbone uses its own ``img_size``.
        patch_size: H and W of the result are multiples of it.

    Returns:
        ``[N, 3, H, W]`` float in [0, 1].
    """
    if len(images) == 0:
        raise ValueError("preprocess: no images given")
    if target_size % patch_size:
        raise ValueError(
            f"preprocess: target_size {target_size} is not a multiple of patch_size {patch_size}"
        )
    tensors = []
    for item in images:
        img = _as_rgb(item) if isinstance(item, Image.Image) else _open_rgb(item)
        tensors.append(resize_for_vggt(img, mode=mode, target_size=target_size, patch_size=patch_size))
    max_h = max(t.shape[1] for t in tensors)
    max_w = max(t.shape[2] for t in tensors)
    padded = []
    for t in tensors:
        pad_h, pad_w = max_h - t.shape[1], max_w - t.shape[2]
        if pad_h or pad_w:
            top, left = pad_h // 2, pad_w // 2
            t = F.pad(t, (left, pad_w - left, top, pad_h - top), value=1.0)
        padded.append(t)
    return torch.stack(padded)  # [N, 3, H, W]
