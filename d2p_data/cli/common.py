"""What both command lines (d2p-data, d2p-eval) share: the app with its global flags (also
after the subcommand), the error mapping, --json output.

Errors: project errors become one `error:` line and their exit code, an interrupt exit code
130, anything else one `internal error:` line — never a traceback."""

import functools
import gc
import json
import logging
import math
import sys
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from .._version import __version__
from ..errors import D2PError
from ..io.fsutil import is_disk_full, no_space_error
from ..log import configure_cli_logging

# What each exit code means; a command's epilog lists the ones it can give (exit_codes).
EXIT_CODE_MEANINGS = {
    0: "done",
    1: "a stage failed",
    2: "bad input or usage, or no space left",
    3: "a missing optional dependency or model",
    4: "scene rejected by a rule (too few registered frames, the 1 px gate)",
    130: "interrupted",
    143: "terminated",
}


def exit_codes(*codes: int, **meanings: str) -> str:
    """A command's epilog: the codes it gives, each with its meaning (or the one given as
    c4='...' for a command whose 4 means something else)."""
    said = [f"{code} {meanings.get(f'c{code}', EXIT_CODE_MEANINGS[code])}" for code in (*codes, 130, 143)]
    return "Exit codes: " + "; ".join(said) + "."


# Flags of the top-level callback that users also type after the subcommand
# (`d2p-data ingest video.mp4 -v`); click only reads them before it.
GLOBAL_FLAGS = ("-v", "-vv", "-vvv", "--verbose", "-q", "--quiet")


def hoist_global_flags(argv: list[str]) -> list[str]:
    """Move the global flags found after the subcommand to the front (up to a `--`)."""
    cut = argv.index("--") if "--" in argv else len(argv)
    flags = [a for a in argv[:cut] if a in GLOBAL_FLAGS]
    rest = [a for a in argv[:cut] if a not in GLOBAL_FLAGS]
    return flags + rest + argv[cut:]


class Terminated(KeyboardInterrupt):
    """SIGTERM (a batch system's stop, `kill`), raised where the process is, as Ctrl-C is: every
    `finally` and cleanup runs (temporary folders, a new scene's half-made folder)."""


def _terminate(signum, frame) -> None:
    raise Terminated()


def run(app) -> None:
    """The console scripts' entry: run the app on sys.argv, then let the process end."""
    import signal

    signal.signal(signal.SIGTERM, _terminate)
    # the quiet handler of the first moments (d2p_data/cli/entry.py) gives way to the
    # ordinary one: from here an interrupt unwinds, cleaning up, and the command says so
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        app(args=hoist_global_flags(sys.argv[1:]))
    except KeyboardInterrupt as exc:  # before or after a command's own handler
        typer.echo("terminated" if isinstance(exc, Terminated) else "interrupted", err=True)
        sys.exit(143 if isinstance(exc, Terminated) else 130)
    finally:
        # The process ends here. Freezing what is alive leaves it to the OS instead of the
        # interpreter's final garbage collections, which took 0.1 s of every command's exit
        # with numpy, OpenCV and PyAV loaded (files are closed, and atexit handlers such as
        # logging's still run).
        gc.freeze()


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item"):  # numpy scalars
        return _plain(value.item())
    if hasattr(value, "__fspath__"):
        return str(value)
    return value


def json_text(document: Any) -> str:
    """One JSON document (NaN as null, paths as strings), for stdout; logs stay on stderr."""
    return json.dumps(_plain(document), indent=2, sort_keys=False)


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
            except KeyboardInterrupt as exc:
                if isinstance(exc, Terminated):
                    typer.echo("terminated (SIGTERM); " + interrupted.partition("; ")[2], err=True)
                    raise typer.Exit(143) from None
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


def make_app(program: str, help_text: str, package: str) -> typer.Typer:
    """A command line with -v/--verbose, -q/--quiet and --version, logging for `package`."""
    app = typer.Typer(no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None, help=help_text)

    def _version(value: bool) -> None:
        if value:
            typer.echo(f"{program} {__version__}")
            raise typer.Exit()

    @app.callback()
    def main_callback(
        verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="More log output (-v: debug).")] = 0,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Warnings and errors only.")] = False,
        version: Annotated[
            Optional[bool],
            typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit."),
        ] = None,
    ) -> None:
        configure_cli_logging(-1 if quiet else verbose, package=package)

    return app
