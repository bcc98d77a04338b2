"""Build every scene of a manifest, several at a time, past failures, with a summary."""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from .errors import D2PError, InputError
from .log import get_logger, progress_bar
from .io.fsutil import ensure_writable_dir
from .manifest import Manifest, SceneSpec
from .parallel import available_cores

log = get_logger(__name__)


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


def build_one(spec: SceneSpec, out: Path, categories: dict, threads: int, force: bool,
              timeout: float | None = None) -> SceneOutcome:
    """One scene of a build, as every executor runs it: never raises for the scene's own faults."""
    from .ingest import ingest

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
        return SceneOutcome(spec.name, spec.category, "failed", "-", f"{exc}; rerun the build to resume it",
                            time.perf_counter() - start, host)
    except Exception as exc:  # one broken scene must not stop the others
        return SceneOutcome(spec.name, spec.category, "failed", "-", f"{type(exc).__name__}: {exc}",
                            time.perf_counter() - start, host)
    last = result.outcomes[-1]
    seconds = time.perf_counter() - start
    if result.rejected:
        return SceneOutcome(spec.name, spec.category, "rejected", last.stage, last.reason or "", seconds, host)
    package = next((o for o in result.outcomes if o.stage == "package"), None)
    detail = f"{package.stats.get('sha256', '')[:16]}" if package else ""
    return SceneOutcome(spec.name, spec.category, "done", last.stage, detail, seconds, host)


def build_dataset(manifest: Manifest, out: Path, *, jobs: int = 1, scenes: list[str] | None = None,
                  force: bool = False, executor: str = "local", address: str | None = None,
                  scene_timeout: float | None = None) -> list[SceneOutcome]:
    """Every scene of the manifest (or the named ones), resumed, past failures; executor local
    (this machine's processes, `jobs` at a time) or ray (a task per scene on a Ray cluster)."""
    if executor not in ("local", "ray"):
        raise InputError(f"unknown executor {executor!r}", hint="local or ray")
    ensure_writable_dir(Path(out))  # one line and exit 2 before any scene starts
    specs = [manifest.scene(name) for name in scenes] if scenes else manifest.scenes
    if executor == "ray":
        from .ray_executor import build_on_ray

        outcomes = build_on_ray(specs, Path(out), manifest.categories, force=force, address=address,
                                timeout=scene_timeout)
    else:
        outcomes = _build_local(specs, Path(out), manifest.categories, jobs, force, scene_timeout)
    order = {spec.name: k for k, spec in enumerate(specs)}
    write_dataset_report(Path(out))
    return sorted(outcomes, key=lambda o: order[o.scene])


def _build_local(specs: list[SceneSpec], out: Path, categories: dict, jobs: int, force: bool,
                 timeout: float | None) -> list[SceneOutcome]:
    threads = max(1, available_cores() // max(1, jobs))
    outcomes: list[SceneOutcome] = []
    with progress_bar(desc="build", total=len(specs), unit="scene") as bar:
        if jobs <= 1:
            for spec in specs:
                outcomes.append(build_one(spec, out, categories, threads, force, timeout))
                bar.update(1)
        else:
            # spawn, not fork: forking a process that already runs COLMAP/FFmpeg threads deadlocks.
            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = [pool.submit(build_one, spec, out, categories, threads, force, timeout)
                           for spec in specs]
                for future in as_completed(futures):
                    outcomes.append(future.result())
                    bar.update(1)
    return outcomes


def write_dataset_report(out: Path) -> Path | None:
    """<out>/index.html over every scene there (each scene's own report is written by its ingest)."""
    from .scene_report import render_dataset

    try:
        path = render_dataset(out, scenes_too=False)
    except Exception as exc:  # noqa: BLE001  (no page is a warning, not a failed build)
        log.warning("dataset report: not written (%s: %s)", type(exc).__name__, exc)
        return None
    log.info("dataset report: %s", path)
    return path
