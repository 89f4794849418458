"""The package's layers (docs/architecture.md): each part of ``z3d`` imports only parts below it.

Every ``import`` and ``from ... import`` in every source file counts, wherever it stands: at
module level, inside a function (a lazy import), or under ``if TYPE_CHECKING:``. A lazy import
still couples the two parts; deferring it changes when the cost is paid, not what depends on
what. Relative imports are resolved against the importing module.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "z3d"

# Bottom first. A part may import itself and any part of a strictly lower layer; parts in
# one layer are independent of each other. Keep this in step with docs/architecture.md.
LAYERS: list[tuple[str, ...]] = [
    ("utils",),
    ("geometry", "layers", "losses", "zoo"),
    ("data", "heads", "diffusion"),
    ("backbones", "world"),
    ("model",),
    ("pipeline", "baselines"),
    ("train", "eval"),
    ("probes",),
    ("demo", "viewer"),
    ("cli",),
]
LAYER_OF = {part: level for level, parts in enumerate(LAYERS) for part in parts}


def _module_name(path: Path) -> tuple[str, ...]:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return parts[:-1] if parts[-1] == "__init__" else parts


def _part(path: Path) -> str:
    """The top-level part a source file belongs to: ``z3d/eval/runner.py`` -> ``eval``."""
    rel = path.relative_to(SRC).parts
    return rel[0] if len(rel) > 1 else Path(rel[0]).stem


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    """Every module a file imports, as ``(line, dotted name)``, relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = _module_name(path) if path.name == "__init__.py" else _module_name(path)[:-1]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                name = ".".join([*base, *([node.module] if node.module else [])])
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            if node.module is None or name == "z3d":  # `from z3d import eval`: a part by name
                found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return found


def _source_files() -> list[Path]:
    return sorted(p for p in SRC.rglob("*.py") if p != SRC / "__init__.py")


def _violations() -> list[str]:
    problems = []
    for path in _source_files():
        part = _part(path)
        if part not in LAYER_OF:
            problems.append(f"{path.relative_to(SRC.parent)}: part {part!r} has no layer; add it to LAYERS")
            continue
        for line, name in _imported_modules(path):
            bits = name.split(".")
            if bits[0] != "z3d" or len(bits) < 2 or bits[1] == part:
                continue
            target = bits[1]
            if target not in LAYER_OF:
                continue  # `from z3d import __version__` and the like: not a part
            if LAYER_OF[target] >= LAYER_OF[part]:
                problems.append(
                    f"{path.relative_to(SRC.parent)}:{line}: {part} (layer {LAYER_OF[part]}) imports "
                    f"{name} ({target}, layer {LAYER_OF[target]})"
                )
    return problems


def test_every_part_imports_only_lower_layers():
    problems = _violations()
    assert not problems, "imports against the layer order (docs/architecture.md):\n" + "\n".join(problems)


def test_every_part_has_a_layer():
    parts = {_part(p) for p in _source_files()}
    assert parts <= set(LAYER_OF), f"parts without a layer: {sorted(parts - set(LAYER_OF))}"
    assert not set(LAYER_OF) - parts, f"layers name parts that do not exist: {sorted(set(LAYER_OF) - parts)}"


def test_package_root_imports_nothing():
    """Importing ``z3d`` has no side effects (STYLE.md): its ``__init__`` imports no part."""
    names = [name for _, name in _imported_modules(SRC / "__init__.py")]
    assert not [n for n in names if n.startswith("z3d")], names


@pytest.mark.parametrize(
    ("code", "expected"),
    [
        ("import z3d.train.loop", "z3d.train.loop"),
        ("from z3d.train import loop", "z3d.train"),
        ("def f():\n    from z3d.train.loop import train", "z3d.train.loop"),
        ("from ..train.loop import train", "z3d.train.loop"),
        ("from .. import train", "z3d.train"),
    ],
)
def test_import_finder_sees_every_form(tmp_path, monkeypatch, code, expected):
    """The checker resolves plain, from, lazy (function-level) and relative imports."""
    fake = tmp_path / "z3d"
    (fake / "eval").mkdir(parents=True)
    source = fake / "eval" / "mod.py"
    source.write_text(code + "\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", fake)
    assert expected in [name for _, name in _imported_modules(source)]


def test_a_lazy_upward_import_is_caught(tmp_path, monkeypatch):
    fake = tmp_path / "z3d"
    for part in ("eval", "train"):
        (fake / part).mkdir(parents=True)
        (fake / part / "__init__.py").write_text("")
    (fake / "__init__.py").write_text("")
    (fake / "train" / "task.py").write_text("")
    (fake / "eval" / "mod.py").write_text("def f():\n    from z3d.train.task import x\n")
    module = sys.modules[__name__]
    monkeypatch.setattr(module, "SRC", fake)
    monkeypatch.setattr(module, "LAYER_OF", {"train": 6, "eval": 6})
    assert [p for p in _violations() if "eval/mod.py:2" in p]


def test_docs_table_matches_the_layers():
    """docs/architecture.md's table and LAYERS name the same parts in the same layers."""
    table = (SRC.parents[1] / "docs" / "architecture.md").read_text(encoding="utf-8")
    documented = {}
    for match in re.finditer(r"^\| (\d+) \| ([^|]+) \|", table, re.MULTILINE):
        documented[int(match.group(1))] = tuple(sorted(re.findall(r"`(\w+)`", match.group(2))))
    assert documented == {level: tuple(sorted(parts)) for level, parts in enumerate(LAYERS)}
