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


@lru_cache(maxsize=1)
def _cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def bf16_supported(device: torch.device | str) -> bool:
    """Whether bf16 matmuls are fast on ``device`` (CUDA with bf16, or a CPU with AMX / AVX512-BF16)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return bool({"amx_bf16", "avx512_bf16"} & _cpu_flags())
    return False
