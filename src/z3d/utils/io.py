"""Files on disk: atomic writing (nothing half-written is ever left behind), JSON objects, model dirs."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


def _unique_sibling(path: Path) -> Path:
    """A name beside ``path`` that nothing else uses (hidden, ``.tmp``)."""
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success.

    The temporary file is not created here: the writer creates it, so it gets the usual
    permissions (the umask's), not the owner-only ones of ``tempfile.mkstemp``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = _unique_sibling(path)
    try:
        yield tmp_path
        tmp_path.touch()  # a writer that wrote nothing leaves an empty file, as before
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary directory beside ``path``; move it onto ``path`` only on success.

    An existing ``path`` is replaced only after the new content is complete.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _unique_sibling(path)
    tmp.mkdir()  # the umask's permissions, not mkdtemp's owner-only ones
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def read_json_object(path: str | os.PathLike, *, error: type[Exception] = ValueError) -> dict[str, Any]:
    """Read a JSON object from ``path``; errors name the file.

    Raises:
        FileNotFoundError: ``path`` is not a file.
        error: the file is not valid JSON or not a JSON object (default ``ValueError``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise error(f"{path}: not valid JSON ({err})") from err
    if not isinstance(payload, dict):
        raise error(f"{path}: expected a JSON object, got {type(payload).__name__}")
    return payload


def resolve_model_dir(path: str | os.PathLike) -> Path:
    """A saved model directory, given either it or a run directory holding ``model/``."""
    path = Path(path)
    if (path / "model" / CONFIG_NAME).is_file() and not (path / WEIGHTS_NAME).is_file():
        return path / "model"
    return path
