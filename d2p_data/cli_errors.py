"""The error mapping both command lines share: project errors become one `error:` line and their
exit code, an interrupt exit code 130, anything else one `internal error:` line — never a traceback."""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import typer

from .errors import D2PError
from .io.fsutil import is_disk_full, no_space_error


def error_handler(log: logging.Logger, interrupted: str):
    """A decorator for typer commands; `interrupted` is what to tell a user who pressed Ctrl-C."""

    def decorate(func):
        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            try:
                return func(*args, **kwargs)
            except D2PError as exc:
                typer.echo(f"error: {exc.one_line()}", err=True)
                raise typer.Exit(exc.exit_code) from None
            except KeyboardInterrupt:
                typer.echo(interrupted, err=True)
                raise typer.Exit(130) from None
            except (typer.Exit, typer.Abort, typer.BadParameter):
                raise
            except Exception as exc:  # a bug, not bad input: still one line, details in the log
                if is_disk_full(exc):  # a full disk met outside a stage (validate, export)
                    error = no_space_error(exc, Path.cwd())
                    typer.echo(f"error: {error.one_line()}", err=True)
                    raise typer.Exit(error.exit_code) from None
                log.debug("internal error", exc_info=True)
                typer.echo(f"internal error: {type(exc).__name__}: {exc} (rerun with -v for details)", err=True)
                raise typer.Exit(1) from None

        return wrapper

    return decorate
