"""Logging and progress helpers. The library only logs; the CLI configures handlers."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

PACKAGE_LOGGER = "d2p_data"


def get_logger(name: str) -> logging.Logger:
    return logging.getLogger(name)


def progress(iterable: Iterable[T], *, desc: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """tqdm on an interactive stderr, a plain iterator otherwise (tqdm's disable=None)."""
    from tqdm import tqdm

    yield from tqdm(iterable, desc=desc, total=total, unit=unit, disable=None, leave=False)


def progress_bar(*, desc: str, total: int | None = None, unit: str = "it"):
    """A manual tqdm bar (for callbacks); silent when stderr is not a terminal."""
    from tqdm import tqdm

    return tqdm(desc=desc, total=total, unit=unit, disable=None, leave=False)


class FileLogHandler(logging.FileHandler):
    """Stage log file handler with a fixed, grep-friendly format."""

    def __init__(self, path):
        super().__init__(path, encoding="utf-8")
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))


class _CurrentStderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time of the record (test runners swap it)."""

    def __init__(self):
        super().__init__()

    @property
    def stream(self):  # type: ignore[override]
        import sys

        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def configure_cli_logging(verbosity: int, package: str = PACKAGE_LOGGER) -> None:
    """-q: warnings only, default: info, -v: debug. Called once by a CLI for its package's loggers."""
    level = logging.WARNING if verbosity < 0 else logging.DEBUG if verbosity > 0 else logging.INFO
    logger = logging.getLogger(package)
    logger.setLevel(logging.DEBUG)
    for handler in list(logger.handlers):
        if getattr(handler, "_d2p_console", False):
            logger.removeHandler(handler)
    handler = _CurrentStderrHandler()
    handler.setLevel(level)
    handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    handler._d2p_console = True  # type: ignore[attr-defined]
    logger.addHandler(handler)


def format_duration(seconds: float) -> str:
    """'45 s', '12 min', '2.5 h': a figure a person plans with."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
