"""VGGT-equivalent image preprocessing: sizes, padding values, RGBA, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from z3d.backbones.preprocess import preprocess_images


def _img(h: int, w: int, mode: str = "RGB", seed: int = 0) -> Image.Image:
    rng = np.random.default_rng(seed)
    channels = 4 if mode == "RGBA" else 3
    return Image.fromarray(rng.integers(0, 256, (h, w, channels), dtype=np.uint8), mode)


@pytest.mark.parametrize(
    "h,w,mode,expected",
    [
        (480, 640, "crop", (392, 518)),  # 4:3 landscape
        (720, 1280, "crop", (294, 518)),  # 16:9
        (640, 480, "crop", (518, 518)),  # portrait: centre-cropped
        (480, 640, "pad", (518, 518)),
        (100, 100, "crop", (518, 518)),
    ],
)
def test_sizes(h, w, mode, expected):
    out = preprocess_images([_img(h, w)], mode=mode)
    assert out.shape == (1, 3, *expected)
    assert out.dtype == torch.float32 and out.min() >= 0.0 and out.max() <= 1.0


def test_round_half_to_even():
    # h * 518 / w / 14 = 18.5 exactly -> Python's round gives 18 (half to even), not 19.
    w = 518
    h = 259  # 259 * 518 / 518 / 14 = 18.5
    assert preprocess_images([_img(h, w)]).shape[-2] == 18 * 14


def test_pad_is_white_and_centred():
    out = preprocess_images([_img(300, 600)], mode="pad")[0]  # content 518 x 259 -> 258 rows -> pad 260
    content_h = round(300 * 518 / 600 / 14) * 14
    top = (518 - content_h) // 2
    assert torch.all(out[:, :top] == 1.0) and torch.all(out[:, top + content_h :] == 1.0)
    assert not torch.all(out[:, top : top + content_h] == 1.0)


def test_rgba_composited_on_white():
    rgba = Image.new("RGBA", (28, 28), (0, 0, 0, 0))  # fully transparent
    out = preprocess_images([rgba], target_size=28)
    assert torch.all(out == 1.0)


def test_mixed_sizes_padded_to_max():
    out = preprocess_images([_img(480, 640), _img(640, 480)])
    assert out.shape == (2, 3, 518, 518)
    assert torch.all(out[0, :, :63] == 1.0)  # 392-row image centred in 518 rows


def test_matches_bicubic_resize_of_pil():
    img = _img(300, 400)
    out = preprocess_images([img], target_size=56)[0]
    ref = np.asarray(img.resize((56, 42), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0
    np.testing.assert_allclose(out.permute(1, 2, 0).numpy(), ref, atol=1e-7)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.png"):
        preprocess_images([tmp_path / "missing.png"])
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="broken.jpg"):
        preprocess_images([bad])
    with pytest.raises(ValueError, match="no images"):
        preprocess_images([])
    with pytest.raises(ValueError, match="multiple of patch_size"):
        preprocess_images([_img(10, 10)], target_size=50)
