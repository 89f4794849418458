"""Fixtures of the toy-world tests: tiny configs, a throw-away furniture cache, the real catalogue."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from z3d.world.furniture import resolve_furniture_root
from z3d.world.generate import WorldConfig
from z3d.world.renderer import RenderConfig


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Never touch ~/.cache from tests."""
    monkeypatch.setenv("Z3D_CACHE", str(tmp_path_factory.getbasetemp() / "z3d_cache"))


@pytest.fixture
def tiny_config() -> WorldConfig:
    """A fallback-furniture world at 32x32 with 4 views (fast, runs anywhere)."""
    return WorldConfig(
        split="train",
        seed=3,
        num_views=4,
        width=32,
        height=32,
        furniture_root=None,
        render=replace(RenderConfig(), ldi_layers=4),
    )


@pytest.fixture(scope="session")
def furniture_root() -> Path:
    """The installed Sweet Home 3D furniture (tests using it are skipped without the package).

    ``Z3D_FURNITURE_DIR=""`` hides an installed package, to test the fallback path alone.
    """
    root = resolve_furniture_root("auto")
    if root is None:
        pytest.skip("sweethome3d-furniture is not installed (apt-get install sweethome3d-furniture)")
    return root
