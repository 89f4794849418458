"""Shared test configuration: seeded, deterministic, CPU-only, no network."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_REFERENCE = REPO_ROOT.parent / "shared" / "reference"


def reference_dirs() -> list[Path]:
    """``../shared/reference`` plus ``$Z3D_EXTRA_REFERENCES`` when set."""
    dirs = [SHARED_REFERENCE]
    extra = os.environ.get("Z3D_EXTRA_REFERENCES")
    if extra:
        dirs.append(Path(extra))
    return dirs


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
