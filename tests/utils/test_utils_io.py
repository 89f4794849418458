"""z3d.utils.io: JSON objects read with errors that name the file; atomic writes leave nothing behind."""

from __future__ import annotations

import os
import stat

import pytest

from z3d.backbones.checkpoint import CheckpointError
from z3d.utils.io import atomic_dir, atomic_path, read_json_object, write_json_atomic


def test_read_json_object(tmp_path):
    path = tmp_path / "a.json"
    write_json_atomic(path, {"x": 1})
    assert read_json_object(path) == {"x": 1}
    with pytest.raises(FileNotFoundError, match="b.json"):
        read_json_object(tmp_path / "b.json")
    path.write_text("{")
    with pytest.raises(ValueError, match="a.json: not valid JSON"):
        read_json_object(path)
    path.write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="expected a JSON object, got list"):
        read_json_object(path, error=CheckpointError)


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def test_atomic_writes_get_the_umask_permissions(tmp_path):
    """Not mkstemp's owner-only 0600 / 0700: checkpoints on a shared cluster stay readable."""
    mask = os.umask(0o022)
    try:
        write_json_atomic(tmp_path / "a.json", {"x": 1})
        with atomic_dir(tmp_path / "model") as tmp:
            (tmp / "w.bin").write_bytes(b"w")
        with atomic_path(tmp_path / "empty.txt"):
            pass  # nothing written: an empty file, as before
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "model").stat().st_mode) == 0o755
    assert (tmp_path / "empty.txt").read_text() == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "empty.txt", "model"]
