"""The command reference, ``docs/cli.md``, generated from the typer app so it cannot drift.

Regenerate it after changing any command::

    python3 -m z3d.cli.docgen > docs/cli.md

``tests/test_docs.py`` fails when the file differs from what this prints. Each command gets its
help text, an example and a table of its options, as ``--help`` lists them. The examples are
:data:`EXAMPLES`; a command without one gets an example made of its required options, so a new
command is documented (if tersely) the moment it exists. The docs test parses every example
against the app, so an example that names a removed option fails too.

The module also resolves a quoted command line to its command (:func:`resolve`), which the docs
test uses to check every ``z3d ...`` line of the documentation.
"""

from __future__ import annotations

import functools
import re
import shlex
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import typer

__all__ = ["EXAMPLES", "Resolved", "iter_commands", "option_names", "render", "resolve"]

# One example per command, keyed by the words after `z3d`. Paths are relative to the repository.
# A key whose command does not exist (yet) is unused.
EXAMPLES: dict[str, str] = {
    "analyze layers": "z3d analyze layers --backbone src/z3d/assets/toy/backbone --data data/toy112 --out runs/layers",
    "analyze z3d": "z3d analyze z3d --checkpoint toy --data data/toy112 --out runs/z3d_diagnostics",
    "bundle": (
        "z3d bundle --out runs/bundle --backbone data/checkpoints/vggt_1b --z3d-1to1 runs/vggt1b_s1/model "
        "--z3d-2to4 runs/vggt1b_s2/model"
    ),
    "convert": "z3d convert data/checkpoints/VGGT-1B/model.pt --out data/checkpoints/vggt_1b --arch vggt_1b",
    "data convert": "z3d data convert hypersim --src data/raw/hypersim --out data/hypersim --split train",
    "data mine": "z3d data mine --root data/toy112",
    "demo": "z3d demo --out z3d_demo",
    "eval": "z3d eval --checkpoint toy --data data/toy112 --protocol 1to1 --out runs/eval/test_1to1",
    "eval backbone": "z3d eval backbone --checkpoint data/checkpoints/backbone_toy_v2 --data data/toy112 --split test",
    "eval compare": (
        "z3d eval compare runs/eval/test_1to1 runs/eval/test_2to4 --a Z3D --b Reprojection "
        "--metrics abs_rel,delta1 --group low"
    ),
    "eval report": 'z3d eval report runs/eval/test_1to1 runs/eval/test_2to4 --labels "1→1,2→4"',
    "features": (
        "z3d features --backbone data/checkpoints/vggt_1b --data data/mix --out data/cache/mix_1to1 "
        "--setting 1to1 --bf16"
    ),
    "figures": "z3d figures --eval-dir runs/eval/test_1to1 --export",
    "info": "z3d info",
    "predict": (
        "z3d predict --images a.jpg b.jpg --targets targets.json --checkpoint runs/z3d_s2/model --out pred "
        "--num-samples 4"
    ),
    "probe ldi": "z3d probe ldi --backbone src/z3d/assets/toy/backbone --data data/toy112 --out runs/ldi",
    "train backbone": "z3d train backbone --data data/toy112 --out runs/backbone_toy",
    "train backbone-export": "z3d train backbone-export --run runs/backbone_toy --step 1000 --out runs/backbone_toy/model_1000",
    "train z3d-error": (
        "z3d train z3d-error --z3d runs/z3d_s2/model --data data/toy112 --val-data data/toy112_val "
        "--out runs/z3d_error"
    ),
    "train z3d-export": "z3d train z3d-export --run runs/z3d_s1 --step 1000 --out runs/z3d_s1/model_1000",
    "train dd": "z3d train dd --data data/toy112 --backbone data/checkpoints/backbone_toy_v2 --out runs/dd_toy",
    "train lvsm": "z3d train lvsm --data data/toy112 --out runs/lvsm_toy",
    "train z3d": (
        "z3d train z3d --config toy --stage 1 --backbone data/checkpoints/backbone_toy_v2 --data data/toy112 "
        "--out runs/z3d_s1"
    ),
    "view": "z3d view --model toy --samples 4",
    "world contact-sheet": "z3d world contact-sheet --root data/world --out sheet.png",
    "world generate": "z3d world generate --out data/world --scenes 20 --views 24 --res 112 --seed 0 --split train",
}


@functools.cache
def _default_root() -> Any:
    from z3d.cli.main import app

    return typer.main.get_command(app)


def _root(app: typer.Typer | None = None) -> Any:
    return _default_root() if app is None else typer.main.get_command(app)


def _context(command: Any, *, info_name: str, parent: Any = None) -> Any:
    # The command's own context class: typer's vendored click or click itself, by typer version.
    return command.context_class(command, parent=parent, info_name=info_name)


def _is_group(command: Any) -> bool:
    return hasattr(command, "list_commands")


def iter_commands(app: typer.Typer | None = None) -> Iterator[tuple[tuple[str, ...], Any, Any]]:
    """Every command and group below ``z3d``, depth first: ``(words, command, context)``."""
    root = _root(app)

    def walk(command: Any, words: tuple[str, ...], ctx: Any) -> Iterator[tuple[tuple[str, ...], Any, Any]]:
        if words:
            yield words, command, ctx
        if _is_group(command):
            for name in sorted(command.list_commands(ctx)):
                sub = command.get_command(ctx, name)
                if sub is not None and not sub.hidden:
                    yield from walk(sub, (*words, name), _context(sub, parent=ctx, info_name=name))

    yield from walk(root, (), _context(root, info_name="z3d"))


def option_names(command: Any) -> set[str]:
    """Every spelling of every option of a command (``--out``, ``--no-fp16``, ``-h``...)."""
    names = {"--help"}
    for param in command.params:
        if param.param_type_name == "option":
            names.update(param.opts)
            names.update(param.secondary_opts)
    return names


@dataclass(frozen=True)
class Resolved:
    """A quoted command line resolved against the app."""

    words: tuple[str, ...]  # the command path after `z3d`
    command: Any
    options: tuple[str, ...]  # the `--options` the line uses
    unknown: tuple[str, ...]  # those the command does not have


def resolve(line: str, app: typer.Typer | None = None) -> Resolved:
    """Resolve ``z3d sub ... --opt value`` to its command and check its options.

    Raises:
        ValueError: the line does not start with ``z3d`` or names no command.
    """
    tokens = shlex.split(line, comments=True)
    if not tokens or tokens[0] != "z3d":
        raise ValueError(f"{line!r}: not a z3d command line")
    command = _root(app)
    ctx = _context(command, info_name="z3d")
    words: list[str] = []
    rest = tokens[1:]
    while _is_group(command) and rest and not rest[0].startswith("-"):
        sub = command.get_command(ctx, rest[0])
        if sub is None:
            break
        words.append(rest.pop(0))
        command, ctx = sub, _context(sub, parent=ctx, info_name=words[-1])
    if not words and rest and not rest[0].startswith("-"):
        raise ValueError(f"{line!r}: z3d has no command {rest[0]!r}")
    if _is_group(command) and not command.params and rest and not rest[0].startswith("-"):
        raise ValueError(f"{line!r}: `z3d {' '.join(words)}` has no command {rest[0]!r}")
    bare = [t.lstrip("[").rstrip("]") for t in rest]  # `[--steps 50]`: an optional option
    used = tuple(t.split("=", 1)[0] for t in bare if _OPTION.fullmatch(t.split("=", 1)[0]))
    known = option_names(command)
    return Resolved(tuple(words), command, used, tuple(o for o in used if o not in known))


_OPTION = re.compile(r"--[A-Za-z0-9][-A-Za-z0-9_]*|-[A-Za-z]")


def _example(words: tuple[str, ...], command: Any) -> str:
    key = " ".join(words)
    if key in EXAMPLES:
        return EXAMPLES[key]
    parts = ["z3d", *words]
    for param in command.params:
        if not param.required:
            continue
        value = (param.name or "value").upper()
        parts += [value] if param.param_type_name == "argument" else [param.opts[0], value]
    return " ".join(parts)


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _help(command: Any) -> str:
    text = (command.help or "").replace("\b\n", "").strip()
    return "\n".join(line.rstrip() for line in text.splitlines())


def _section(words: tuple[str, ...], command: Any, ctx: Any) -> list[str]:
    level = "#" * (len(words) + 1)
    lines = [f"{level} `z3d {' '.join(words)}`", "", _help(command), ""]
    if _is_group(command):
        subs = [n for n in sorted(command.list_commands(ctx)) if not command.get_command(ctx, n).hidden]
        lines += ["Commands: " + ", ".join(f"`{n}`" for n in subs) + ".", ""]
    if not _is_group(command) or command.params or " ".join(words) in EXAMPLES:
        lines += ["```bash", _example(words, command), "```", ""]
    usage = command.collect_usage_pieces(ctx)
    lines += [f"Usage: `z3d {' '.join(words)} {' '.join(usage)}`".rstrip(), ""]
    records = []
    for param in command.params:
        if param.hidden:
            continue
        record = param.get_help_record(ctx)
        if record is None:  # arguments have no help record in click
            record = (param.make_metavar(ctx) if hasattr(param, "make_metavar") else param.name.upper(), "")
        records.append((param.param_type_name, *record))
    if records:
        lines += ["| argument or option | meaning |", "|---|---|"]
        lines += [f"| `{_cell(name)}` | {_cell(meaning) or '–'} |" for _, name, meaning in records]
        lines.append("")
    return lines


def render(app: typer.Typer | None = None) -> str:
    """The whole of ``docs/cli.md``."""
    root = _root(app)
    commands = list(iter_commands(app))
    lines = [
        "# Command reference: `z3d`",
        "",
        "<!-- Generated by `python3 -m z3d.cli.docgen > docs/cli.md`; do not edit by hand. -->",
        "",
        _help(root),
        "",
        "Every command takes `--help`. Paths in the examples are relative to the repository root.",
        "",
    ]
    for words, _command, _ in commands:
        anchor = "z3d-" + "-".join(words)
        lines.append(f"{'  ' * (len(words) - 1)}- [`z3d {' '.join(words)}`](#{anchor})")
    lines.append("")
    for words, command, ctx in commands:
        lines += _section(words, command, ctx)
    return "\n".join(lines).rstrip() + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Print ``docs/cli.md`` (``python3 -m z3d.cli.docgen > docs/cli.md``)."""
    if argv is None:
        argv = sys.argv[1:]
    if argv:
        print("usage: python3 -m z3d.cli.docgen > docs/cli.md", file=sys.stderr)
        return 2
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
