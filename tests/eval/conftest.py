"""The evaluation tests run single-threaded (the mined world and model bundle are in tests/conftest.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _single_threaded(one_thread):
    """Every test below tests/eval uses the root conftest's ``one_thread``."""
    yield
