"""The ``z3d`` command tree (typer).

Each family of subcommands lives in its own module under ``z3d.cli`` and exposes a
``typer.Typer`` named ``app``; this module only composes them, so importing it stays cheap
(heavy imports happen inside the commands).
"""

from __future__ import annotations

import typer

from z3d.cli import convert as _convert
from z3d.cli import info as _info

app = typer.Typer(
    name="z3d",
    help="Zero-Shot Novel Depth Synthesis: depth at cameras nobody photographed.",
    no_args_is_help=True,
    add_completion=False,
)

app.command("convert")(_convert.convert)
app.command("info")(_info.info)


def _register_optional() -> None:
    """Attach subcommand groups that other modules provide (world, data, ...)."""
    import importlib

    for module_name, group in (("z3d.cli.world", "world"), ("z3d.cli.data", "data")):
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:
                raise
            continue
        app.add_typer(module.app, name=group)


_register_optional()


if __name__ == "__main__":
    app()
