"""One rule for every command: a bad input is one line on stderr naming the file and field, exit 2.

The project reports bad input as ``ValueError`` / ``KeyError`` / ``OSError`` (``FileNotFoundError``,
``PermissionError``) whose message starts with the file or option at fault, and as
``typer.BadParameter`` from the commands' own checks. :func:`wrap_commands` wraps every
command of the tree so that these end as ``error: <message>`` and exit status 2 instead of a
traceback; ``z3d --debug ...`` or ``Z3D_DEBUG=1`` lets them propagate (full traceback).
Any other exception is a bug and always shows its traceback.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from contextvars import ContextVar
from typing import Any

import typer

__all__ = ["EXIT_BAD_INPUT", "debug_enabled", "format_error", "one_line_errors", "set_debug", "wrap_commands"]

EXIT_BAD_INPUT = 2
DEBUG_ENV = "Z3D_DEBUG"
_USER_ERRORS = (ValueError, KeyError, OSError)
# Set by the root command's --debug for the invocation in progress (a context variable, so an
# invocation never sees another's flag).
_DEBUG: ContextVar[bool] = ContextVar("z3d_debug", default=False)


def set_debug(enabled: bool) -> None:
    """Record the root command's ``--debug`` for this invocation."""
    _DEBUG.set(bool(enabled))


def debug_enabled() -> bool:
    """``--debug`` on the root command, or ``Z3D_DEBUG`` set to a true value."""
    if os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes", "on"):
        return True
    return _DEBUG.get()


def format_error(err: BaseException) -> str:
    """The one line shown for ``err`` (the file and field come first in the project's messages)."""
    if isinstance(err, typer.BadParameter):
        text = err.message or err.format_message()
    elif isinstance(err, KeyError) and err.args:
        text = str(err.args[0])
    elif isinstance(err, OSError) and err.filename is not None and str(err.filename) not in str(err.args[-1]):
        text = f"{err.filename}: {err.strerror or err}"
    else:
        text = str(err) or type(err).__name__
    return " ".join(text.split())  # one line, whatever the message held


def one_line_errors(callback: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a command callback: user errors -> ``error: ...`` on stderr, exit 2 (unless debugging)."""
    if getattr(callback, "_z3d_wrapped", False):
        return callback

    @functools.wraps(callback)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return callback(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except (*_USER_ERRORS, typer.BadParameter) as err:
            if debug_enabled():
                raise
            typer.echo(f"error: {format_error(err)}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None

    wrapper._z3d_wrapped = True  # type: ignore[attr-defined]
    return wrapper


def wrap_commands(app: typer.Typer) -> typer.Typer:
    """Apply :func:`one_line_errors` to every command and group callback of ``app``, recursively."""
    for info in app.registered_commands:
        if info.callback is not None:
            info.callback = one_line_errors(info.callback)
    callback = app.registered_callback
    if callback is not None and callback.callback is not None:
        callback.callback = one_line_errors(callback.callback)
    for group in app.registered_groups:
        if group.typer_instance is not None:
            wrap_commands(group.typer_instance)
    return app
