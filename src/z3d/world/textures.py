"""Procedural, seamlessly tiling textures for room surfaces (generated in code from a seed).

Noise is made periodic by construction (white noise filtered in the Fourier domain), so every
texture tiles without seams when the renderer wraps UVs. Each generator takes a
``numpy.random.Generator`` and returns ``[size, size, 3]`` uint8 RGB.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np

TextureKind = Literal[
    "wood_planks", "tiles", "plaster", "carpet", "brick", "concrete", "wallpaper", "ceiling_tiles"
]

# Which kinds suit which room surface.
FLOOR_KINDS: tuple[TextureKind, ...] = ("wood_planks", "tiles", "carpet", "concrete")
WALL_KINDS: tuple[TextureKind, ...] = ("plaster", "wallpaper", "brick", "plaster", "concrete")
CEILING_KINDS: tuple[TextureKind, ...] = ("plaster", "ceiling_tiles")


def periodic_noise(
    rng: np.random.Generator, size: int, *, scale: float, aniso: tuple[float, float] = (1, 1)
) -> np.ndarray:
    """Smooth, periodic noise in ``[-1, 1]`` (Gaussian low-pass of white noise via FFT).

    Args:
        rng: random generator.
        size: output side in pixels.
        scale: correlation length in pixels.
        aniso: stretch of the correlation length along (rows, cols).

    Returns:
        ``[size, size]`` float64.
    """
    white = rng.standard_normal((size, size))
    freq = np.fft.fftfreq(size)
    fy, fx = np.meshgrid(freq * aniso[0], freq * aniso[1], indexing="ij")
    kernel = np.exp(-2.0 * (np.pi * scale) ** 2 * (fx**2 + fy**2))
    smooth = np.real(np.fft.ifft2(np.fft.fft2(white) * kernel))
    return smooth / max(np.abs(smooth).max(), 1e-12)


def _random_colour(rng: np.random.Generator, base: np.ndarray, jitter: float) -> np.ndarray:
    return np.clip(base + rng.uniform(-jitter, jitter, size=3), 0.0, 1.0)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def wood_planks(rng: np.random.Generator, size: int) -> np.ndarray:
    """Parallel planks with grain, staggered joints and per-plank tint."""
    base = _random_colour(rng, np.array([0.55, 0.38, 0.22]), 0.12)
    num_planks = int(rng.integers(4, 8))
    rows = np.arange(size)
    plank = rows * num_planks // size  # plank index per row
    grain = periodic_noise(rng, size, scale=1.5, aniso=(1.0, 0.08))  # long along the plank
    fine = periodic_noise(rng, size, scale=0.7)
    tint = rng.uniform(-0.08, 0.08, size=(num_planks, 1))
    img = base[None, None, :] * (
        1.0 + 0.18 * grain[..., None] + 0.05 * fine[..., None] + tint[plank][..., None]
    )
    gap = (rows * num_planks) % size < max(1, size // 128)  # dark joints between planks
    img[gap] *= 0.45
    offsets = rng.integers(0, size, size=num_planks)
    cols = np.arange(size)
    for k in range(num_planks):
        joint = ((cols + offsets[k]) % size) < max(1, size // 160)
        img[np.ix_(plank == k, joint)] *= 0.5
    return _to_uint8(img)


def tiles(rng: np.random.Generator, size: int) -> np.ndarray:
    """Square ceramic tiles with grout lines and slight per-tile variation."""
    base = _random_colour(rng, np.array([0.78, 0.76, 0.72]), 0.18)
    num = int(rng.choice([2, 4, 5]))
    cell = size // num
    idx = np.arange(size) // cell
    tone = rng.uniform(-0.06, 0.06, size=(num + 1, num + 1))
    img = base[None, None, :] * (1.0 + tone[idx[:, None], idx[None, :]][..., None])
    img = img + 0.03 * periodic_noise(rng, size, scale=2.0)[..., None]
    grout = (np.arange(size) % cell) < max(1, size // 96)
    grout_colour = _random_colour(rng, np.array([0.45, 0.44, 0.42]), 0.1)
    img[grout, :] = grout_colour
    img[:, grout] = grout_colour
    return _to_uint8(img)


def plaster(rng: np.random.Generator, size: int) -> np.ndarray:
    """Painted plaster: a light colour with soft blotches and fine grain."""
    base = _random_colour(rng, np.array([0.84, 0.82, 0.76]), 0.14)
    img = base[None, None, :] * (
        1.0
        + 0.05 * periodic_noise(rng, size, scale=12.0)[..., None]
        + 0.025 * periodic_noise(rng, size, scale=1.0)[..., None]
    )
    return _to_uint8(img)


def carpet(rng: np.random.Generator, size: int) -> np.ndarray:
    """Carpet: a saturated colour with dense fibre noise."""
    base = _random_colour(rng, np.array([0.45, 0.40, 0.40]), 0.25)
    img = base[None, None, :] * (1.0 + 0.12 * periodic_noise(rng, size, scale=0.6)[..., None])
    img *= 1.0 + 0.06 * periodic_noise(rng, size, scale=8.0)[..., None]
    return _to_uint8(img)


def brick(rng: np.random.Generator, size: int) -> np.ndarray:
    """Running-bond brick wall with mortar."""
    base = _random_colour(rng, np.array([0.62, 0.30, 0.22]), 0.1)
    rows_per = 8
    course = size // rows_per
    r = np.arange(size)
    course_idx = r // course
    brick_w = size // 4
    c = np.arange(size)
    shift = (course_idx % 2) * (brick_w // 2)
    col_idx = (c[None, :] + shift[:, None]) // brick_w
    tone = rng.uniform(-0.12, 0.12, size=(rows_per + 1, 6))
    img = base[None, None, :] * (1.0 + tone[course_idx[:, None], col_idx % 6][..., None])
    img = img + 0.04 * periodic_noise(rng, size, scale=1.0)[..., None]
    mortar = np.array([0.75, 0.73, 0.70])
    img[(r % course) < max(1, size // 80)] = mortar
    vertical = ((c[None, :] + shift[:, None]) % brick_w) < max(1, size // 80)
    img[vertical] = mortar
    return _to_uint8(img)


def concrete(rng: np.random.Generator, size: int) -> np.ndarray:
    """Grey concrete with blotches and speckles."""
    base = _random_colour(rng, np.array([0.62, 0.62, 0.60]), 0.08)
    n = 0.08 * periodic_noise(rng, size, scale=6.0) + 0.05 * periodic_noise(rng, size, scale=0.8)
    return _to_uint8(base[None, None, :] * (1.0 + n[..., None]))


def wallpaper(rng: np.random.Generator, size: int) -> np.ndarray:
    """Vertical-stripe wallpaper in two related tones."""
    base = _random_colour(rng, np.array([0.75, 0.72, 0.62]), 0.2)
    other = np.clip(base * rng.uniform(0.8, 0.95), 0.0, 1.0)
    num = int(rng.choice([4, 8, 16]))
    stripe = (np.arange(size) * num // size) % 2 == 1
    img = np.tile(base, (size, size, 1))
    img[:, stripe] = other
    img *= 1.0 + 0.02 * periodic_noise(rng, size, scale=1.0)[..., None]
    return _to_uint8(img)


def ceiling_tiles(rng: np.random.Generator, size: int) -> np.ndarray:
    """Suspended-ceiling panels: white speckled squares in a metal grid."""
    img = np.full((size, size, 3), 0.9) * (1.0 + 0.04 * periodic_noise(rng, size, scale=0.6)[..., None])
    grid = (np.arange(size) % (size // 2)) < max(1, size // 64)
    img[grid, :] = 0.7
    img[:, grid] = 0.7
    return _to_uint8(img)


TEXTURES: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "wood_planks": wood_planks,
    "tiles": tiles,
    "plaster": plaster,
    "carpet": carpet,
    "brick": brick,
    "concrete": concrete,
    "wallpaper": wallpaper,
    "ceiling_tiles": ceiling_tiles,
}

# Metres covered by one repeat of each texture (sets the apparent scale of planks, tiles, ...).
TEXTURE_SCALE_M: dict[str, float] = {
    "wood_planks": 1.2,
    "tiles": 1.0,
    "plaster": 2.0,
    "carpet": 1.0,
    "brick": 1.0,
    "concrete": 2.0,
    "wallpaper": 1.0,
    "ceiling_tiles": 1.2,
}


def make_texture(kind: TextureKind, rng: np.random.Generator, *, size: int = 256) -> np.ndarray:
    """Generate a texture of ``kind``.

    Args:
        kind: one of :data:`TEXTURES`.
        rng: random generator (the texture is a pure function of its state).
        size: side in pixels (>= 16).

    Returns:
        ``[size, size, 3]`` uint8 RGB.
    """
    if kind not in TEXTURES:
        raise ValueError(f"texture kind: {kind!r} is not one of {sorted(TEXTURES)}")
    if size < 16:
        raise ValueError(f"texture size: expected >= 16, got {size}")
    return TEXTURES[kind](rng, size)
