"""Build every scene of a manifest, several at a time, past failures, with a summary."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from ..errors import InputError
from ..io.fsutil import ensure_writable_dir
from ..log import get_logger
from ..manifest import Manifest, SceneSpec
from ..parallel import available_cores
from ..scene_report import render_dataset
from .progress import BuildProgress
from .ray import build_on_ray
from .scene import SceneOutcome, build_one

log = get_logger(__name__)


def build_dataset(
    manifest: Manifest,
    out: Path,
    *,
    jobs: int = 1,
    scenes: list[str] | None = None,
    force: bool = False,
    executor: str = "local",
    address: str | None = None,
    scene_timeout: float | None = None,
) -> list[SceneOutcome]:
    """Every scene of the manifest (or the named ones), resumed, past failures; executor local
    (this machine's processes, `jobs` at a time) or ray (a task per scene on a Ray cluster)."""
    if executor not in ("local", "ray"):
        raise InputError(f"unknown executor {executor!r}", hint="local or ray")
    ensure_writable_dir(Path(out))  # one line and exit 2 before any scene starts
    specs = [manifest.scene(name) for name in scenes] if scenes else manifest.scenes
    if executor == "ray":
        outcomes = build_on_ray(
            specs, Path(out), manifest.categories, force=force, address=address, timeout=scene_timeout
        )
    else:
        outcomes = _build_local(specs, Path(out), manifest.categories, jobs, force, scene_timeout)
    order = {spec.name: k for k, spec in enumerate(specs)}
    write_dataset_report(Path(out))
    return sorted(outcomes, key=lambda o: order[o.scene])


def _build_local(
    specs: list[SceneSpec], out: Path, categories: dict, jobs: int, force: bool, timeout: float | None
) -> list[SceneOutcome]:
    threads = max(1, available_cores() // max(1, jobs))
    outcomes: list[SceneOutcome] = []
    with BuildProgress(specs, out, parallel=jobs) as progress:
        if jobs <= 1:
            for spec in specs:
                progress.started(spec)
                outcomes.append(build_one(spec, out, categories, threads, force, timeout))
                progress.finished(outcomes[-1])
        else:
            # spawn, not fork: forking a process that already runs COLMAP/FFmpeg threads deadlocks.
            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = [pool.submit(build_one, spec, out, categories, threads, force, timeout) for spec in specs]
                # the pool starts scenes in the order given, one as each worker frees: the first
                # `jobs` now, then the next one each time a scene ends
                waiting = list(specs)
                for spec in waiting[:jobs]:
                    progress.started(spec)
                del waiting[:jobs]
                for future in as_completed(futures):
                    outcomes.append(future.result())
                    progress.finished(outcomes[-1])
                    if waiting:
                        progress.started(waiting.pop(0))
    return outcomes


def write_dataset_report(out: Path) -> Path | None:
    """<out>/index.html over every scene there (each scene's own report is written by its ingest)."""

    try:
        path = render_dataset(out, scenes_too=False)
    except Exception as exc:  # noqa: BLE001  (no page is a warning, not a failed build)
        log.warning("dataset report: not written (%s: %s)", type(exc).__name__, exc)
        return None
    log.info("dataset report: %s", path)
    return path
