"""``z3d info``: versions and what this machine offers."""

from __future__ import annotations

from z3d.cli.errors import one_line_errors


@one_line_errors
def info() -> None:
    """Print z3d, torch and device facts."""
    import torch
    from rich.console import Console
    from rich.table import Table

    import z3d

    table = Table(title="z3d")
    table.add_column("what")
    table.add_column("value")
    table.add_row("z3d", z3d.__version__)
    table.add_row("torch", torch.__version__)
    table.add_row("cuda", str(torch.cuda.is_available()))
    table.add_row("threads", str(torch.get_num_threads()))
    Console().print(table)
