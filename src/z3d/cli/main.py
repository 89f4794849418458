"""The ``z3d`` command tree (typer).

Each family of subcommands lives in its own module under ``z3d.cli``; this module only
composes them. The command modules import their heavy dependencies (torch models,
diffusers, accelerate) inside the commands, so ``z3d --help`` stays fast.
"""

from __future__ import annotations

import typer

from z3d.cli import (
    analyze,
    bundle,
    convert,
    data,
    demo,
    evaluate,
    figures,
    info,
    predict,
    probe,
    train,
    train_baselines,
    train_z3d,
    view,
    world,
)
from z3d.cli.errors import set_debug, wrap_commands

app = typer.Typer(
    name="z3d",
    help="Zero-Shot Novel Depth Synthesis: depth at cameras nobody photographed.",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def _root(
    debug: bool = typer.Option(
        False, "--debug", help="show the full traceback of an error (also: Z3D_DEBUG=1)"
    ),
) -> None:
    """Zero-Shot Novel Depth Synthesis: depth at cameras nobody photographed."""
    set_debug(debug)


app.command("bundle")(bundle.bundle)
app.command("demo")(demo.demo)
app.command("info")(info.info)
app.command("convert")(convert.convert)
app.command("predict")(predict.predict)
app.command("features")(train_z3d.features_command)
app.command("figures")(figures.figures)
app.command("view")(view.view)

# `z3d train backbone | z3d | dd | lvsm`: one group, one loop.
train.app.command("z3d")(train_z3d.z3d_command)
train.app.command("z3d-export")(train_z3d.z3d_export_command)
train.app.command("z3d-error")(train_z3d.z3d_error_command)
train.app.command("dd")(train_baselines.dd_command)
train.app.command("lvsm")(train_baselines.lvsm_command)
app.add_typer(train.app, name="train")

app.add_typer(world.app, name="world")
app.add_typer(data.app, name="data")
app.add_typer(evaluate.app, name="eval")
app.add_typer(probe.app, name="probe")
app.add_typer(analyze.app, name="analyze")
wrap_commands(app)  # every command: a bad input is one line naming the file and field, exit 2


if __name__ == "__main__":
    app()
