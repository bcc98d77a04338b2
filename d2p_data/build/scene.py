"""One scene of a build, as every executor (local processes, Ray tasks) runs it: ingest under
a time limit, and an outcome instead of an exception for the scene's own faults."""

from __future__ import annotations

import contextlib
import signal
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ..errors import D2PError
from ..ingest import ingest
from ..manifest import SceneSpec


@dataclass(frozen=True)
class SceneOutcome:
    scene: str
    category: str
    status: str  # done | rejected | failed
    stage: str
    detail: str
    seconds: float
    host: str = ""  # the machine that built it


class SceneTimeout(Exception):
    """A scene ran past the build's per-scene time limit."""


@contextlib.contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raise SceneTimeout in this (main) thread after `seconds`. Python delivers the signal
    between two bytecodes, so the limit takes effect when a running COLMAP call returns."""
    if not seconds or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum, frame):
        raise SceneTimeout(f"ran past the per-scene time limit of {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def build_one(
    spec: SceneSpec, out: Path, categories: dict, threads: int, force: bool, timeout: float | None = None
) -> SceneOutcome:
    """One scene of a build, as every executor runs it: never raises for the scene's own faults."""

    host = socket.gethostname()
    start = time.perf_counter()
    overrides = {stage: {"num_threads": threads} for stage in ("sfm", "undistort")}
    for stage, values in spec.options.items():  # a thread count set in the manifest wins
        if "num_threads" in values:
            overrides.get(stage, {}).pop("num_threads", None)
    try:
        with time_limit(timeout):
            result = ingest(spec, out, manifest_categories=categories, overrides=overrides, force=force)
    except D2PError as exc:
        return SceneOutcome(spec.name, spec.category, "failed", "-", exc.one_line(), time.perf_counter() - start, host)
    except SceneTimeout as exc:
        return SceneOutcome(
            spec.name,
            spec.category,
            "failed",
            "-",
            f"{exc}; rerun the build to resume it",
            time.perf_counter() - start,
            host,
        )
    except Exception as exc:  # one broken scene must not stop the others
        return SceneOutcome(
            spec.name, spec.category, "failed", "-", f"{type(exc).__name__}: {exc}", time.perf_counter() - start, host
        )
    last = result.outcomes[-1]
    seconds = time.perf_counter() - start
    if result.rejected:
        return SceneOutcome(spec.name, spec.category, "rejected", last.stage, last.reason or "", seconds, host)
    package = next((o for o in result.outcomes if o.stage == "package"), None)
    detail = f"{package.stats.get('sha256', '')[:16]}" if package else ""
    return SceneOutcome(spec.name, spec.category, "done", last.stage, detail, seconds, host)
