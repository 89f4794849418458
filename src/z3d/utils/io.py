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


def _umask() -> int:
    """The process umask, read without changing it where the OS allows."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)  # no read-only query elsewhere: set and restore at once
    os.umask(old)
    return old


def file_mode() -> int:
    """The mode of a new regular file under the umask (``0o644`` under the usual ``022``)."""
    return 0o666 & ~_umask()


def _normalise_modes(path: Path) -> None:
    """Give every regular file under ``path`` the umask's mode.

    Some writers (safetensors' ``save_file``) create owner-only (``0600``) files while others
    follow the umask; one rule holds for everything written through this module.
    """
    mode = file_mode()
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file() and not p.is_symlink()]
    for file in files:
        if file.stat().st_mode & 0o777 != mode:
            file.chmod(mode)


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
        _normalise_modes(tmp_path)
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
        _normalise_modes(tmp)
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


def remove_outputs(root: str | os.PathLike, names) -> None:
    """Delete the files or folders ``root / name`` for each of ``names`` that exists (a run's own outputs)."""
    for name in names:
        target = Path(root) / name
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()


def is_nonempty(path: str | os.PathLike) -> bool:
    """Whether ``path`` exists and is a file or a directory with at least one entry."""
    path = Path(path)
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


def check_output_dir(path: str | os.PathLike, *, overwrite: bool, field: str = "--out") -> Path:
    """Refuse an existing non-empty output unless ``overwrite``; check its parent is writable.

    Nothing is deleted here: a writer given ``overwrite`` replaces the old content only once
    the new one is complete (:func:`atomic_dir`).

    Raises:
        ValueError: ``path`` holds something and ``overwrite`` is false, or it is a file.
        PermissionError: the nearest existing parent of ``path`` is not writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{field}: {path} exists and is not a directory")
    if is_nonempty(path) and not overwrite:
        raise ValueError(f"{field}: {path} exists and is not empty (pass --overwrite to replace it)")
    check_writable_parent(path, field=field)
    return path


def check_writable_parent(path: str | os.PathLike, *, field: str = "--out") -> None:
    """Raise ``PermissionError`` naming ``field`` when ``path`` cannot be created or written."""
    path = Path(path).absolute()
    probe = path if path.exists() else path.parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{field}: {probe} is a file, so {path} cannot be created")
    trial = _unique_sibling(probe / "probe")
    try:  # os.access says yes to root on read-only mounts: try it for real
        trial.mkdir()
        trial.rmdir()
    except OSError as err:
        raise PermissionError(
            f"{field}: {probe} is not writable ({err.strerror}; cannot write {path})"
        ) from None
