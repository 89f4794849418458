"""Runtime knobs, set by the CLI (never at import time): threads, seeds, matmul precision."""

from __future__ import annotations

import random
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch


@dataclass(frozen=True, kw_only=True)
class RuntimeConfig:
    """Process-wide settings applied once by :func:`setup_runtime`."""

    seed: int = 0
    num_threads: int | None = None
    allow_tf32: bool = True
    deterministic: bool = False


def setup_runtime(config: RuntimeConfig) -> None:
    """Seed every RNG and set torch's global knobs."""
    random.seed(config.seed)
    np.random.seed(config.seed % 2**32)
    torch.manual_seed(config.seed)
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    if torch.cuda.is_available():
        torch.backends.cuda.matmul.allow_tf32 = config.allow_tf32
        torch.backends.cudnn.allow_tf32 = config.allow_tf32
    if config.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


# CPU features that make bf16 matmuls faster than fp32 (oneDNN's native bf16 paths). AVX2 and
# plain AVX-512F only convert bf16 to fp32 around fp32 FMAs: bf16 is then several times slower
# than fp32, so "auto" must not pick it there.
FAST_BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})


@lru_cache(maxsize=1)
def _read_cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (``/proc/cpuinfo``; empty where it cannot be read)."""
    return _read_cpu_flags()


def bf16_supported(device: torch.device | str) -> bool:
    """Whether bf16 matmuls are faster than fp32 on ``device``: what ``precision="auto"`` picks.

    CUDA: a device with bf16 support. CPU: only with AMX-BF16 or AVX512-BF16
    (:data:`FAST_BF16_CPU_FLAGS`); on AVX2 (and AVX-512F without BF16) oneDNN emulates bf16
    and fp32 is the faster dtype. Other devices: False.
    """
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return bool(FAST_BF16_CPU_FLAGS & cpu_flags()) and torch.backends.mkldnn.is_available()
    return False
