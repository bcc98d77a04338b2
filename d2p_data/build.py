"""Build every scene of a manifest, several at a time, past failures, with a summary."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from .errors import D2PError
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


def _build_one(spec: SceneSpec, out: Path, categories: dict, threads: int, force: bool) -> SceneOutcome:
    import time

    from .pipeline import ingest

    start = time.perf_counter()
    overrides = {stage: {"num_threads": threads} for stage in ("sfm", "undistort")}
    for stage, values in spec.options.items():  # a thread count set in the manifest wins
        if "num_threads" in values:
            overrides.get(stage, {}).pop("num_threads", None)
    try:
        result = ingest(spec, out, manifest_categories=categories, overrides=overrides, force=force)
    except D2PError as exc:
        return SceneOutcome(spec.name, spec.category, "failed", "-", exc.one_line(), time.perf_counter() - start)
    except Exception as exc:  # one broken scene must not stop the others
        return SceneOutcome(spec.name, spec.category, "failed", "-", f"{type(exc).__name__}: {exc}",
                            time.perf_counter() - start)
    last = result.outcomes[-1]
    seconds = time.perf_counter() - start
    if result.rejected:
        return SceneOutcome(spec.name, spec.category, "rejected", last.stage, last.reason or "", seconds)
    package = next((o for o in result.outcomes if o.stage == "package"), None)
    detail = f"{package.stats.get('sha256', '')[:16]}" if package else ""
    return SceneOutcome(spec.name, spec.category, "done", last.stage, detail, seconds)


def build_dataset(manifest: Manifest, out: Path, *, jobs: int = 1, scenes: list[str] | None = None,
                  force: bool = False) -> list[SceneOutcome]:
    ensure_writable_dir(Path(out))  # one line and exit 2 before any scene starts
    specs = [manifest.scene(name) for name in scenes] if scenes else manifest.scenes
    threads = max(1, available_cores() // max(1, jobs))
    outcomes: list[SceneOutcome] = []
    with progress_bar(desc="build", total=len(specs), unit="scene") as bar:
        if jobs <= 1:
            for spec in specs:
                outcomes.append(_build_one(spec, out, manifest.categories, threads, force))
                bar.update(1)
        else:
            # spawn, not fork: forking a process that already runs COLMAP/FFmpeg threads deadlocks.
            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = [pool.submit(_build_one, spec, out, manifest.categories, threads, force)
                           for spec in specs]
                for future in as_completed(futures):
                    outcomes.append(future.result())
                    bar.update(1)
    order = {spec.name: k for k, spec in enumerate(specs)}
    write_dataset_report(Path(out))
    return sorted(outcomes, key=lambda o: order[o.scene])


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
