"""The analysis scripts behind docs/models.md tables (docs/analysis/): they import and parse their arguments."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = sorted((Path(__file__).resolve().parents[1] / "docs" / "analysis").glob("*.py"))


def test_there_are_analysis_scripts() -> None:
    assert {p.name for p in SCRIPTS} >= {"fit_subset.py", "seen_pixels.py", "seen_tolerance.py"}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_analysis_script_help(script: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "--data" in result.stdout


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_analysis_script_needs_its_data(script: Path) -> None:
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "--data" in result.stderr
