"""The evaluation tests run single-threaded (the mined world and model bundle are in tests/conftest.py)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny models are dispatch-bound: one thread is as fast and never oversubscribes the runner."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
