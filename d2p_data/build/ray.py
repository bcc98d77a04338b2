"""Scenes as Ray tasks: `build --executor ray`.

Each scene is one task, not a chain of stage tasks. The stages of one scene run one after the
other on the same files and share their state (state.json, the scene lock, COLMAP's database),
so a chain would only add scheduling and data movement between nodes. The runner already
resumes a scene from its last finished stage, so a task that Ray retries after its worker died
picks up where the scene stopped.

The output folder must be on storage every node sees (a shared file system). Before it submits
anything, the driver writes a token file there, and each task checks that it can see the token
before it starts. A node that cannot see the output folder therefore fails its scene at once
with one line, instead of building the scene on its local disk.
"""

from __future__ import annotations

import os
import socket
import uuid
from pathlib import Path

from ..ingest import resolve_options
from ..log import get_logger
from ..ray_executor import MAX_RETRIES, ray_session
from .progress import BuildProgress
from .scene import SceneOutcome, build_one

log = get_logger(__name__)

# CPUs a scene asks for when its options leave the thread count to the machine (-1).
DEFAULT_SCENE_CPUS = 2
TOKEN_PREFIX = ".d2p-build-"


def scene_resources(spec, categories: dict) -> dict[str, float]:
    """What a scene's task asks Ray for: its sfm thread count in CPUs, a GPU when its options
    run ONNX models on CUDA."""

    options = resolve_options(spec.category, manifest_categories=categories, scene_options=spec.options)
    threads = options["sfm"].num_threads
    cpus = float(threads if threads and threads > 0 else DEFAULT_SCENE_CPUS)
    gpu = options["sfm"].aliked_lightglue.device == "cuda" or (
        spec.anonymise and "CUDAExecutionProvider" in options["anonymise"].providers
    )
    return {"num_cpus": cpus, "num_gpus": 1.0 if gpu else 0.0}


def _scene_task(spec, out: Path, categories: dict, threads: int, force: bool, timeout: float | None, token: str):
    if not (Path(out) / token).is_file():
        return SceneOutcome(
            spec.name,
            spec.category,
            "failed",
            "-",
            f"{out} is not the build's output folder on {socket.gethostname()}: put --out on "
            "storage every node sees (a shared file system)",
            0.0,
            socket.gethostname(),
        )
    return build_one(spec, out, categories, threads, force, timeout)


def build_on_ray(
    specs: list, out: Path, categories: dict, *, force: bool, address: str | None, timeout: float | None
) -> list:
    """Every scene as a Ray task; outcomes in the order the scenes finish."""
    token = f"{TOKEN_PREFIX}{uuid.uuid4().hex}"
    (Path(out) / token).write_text(f"{socket.gethostname()} {os.getpid()}\n", encoding="utf-8")
    try:
        with ray_session(address) as ray:
            task = ray.remote(max_retries=MAX_RETRIES, retry_exceptions=False)(_scene_task)
            refs, cpus = {}, []
            for spec in specs:
                res = scene_resources(spec, categories)
                cpus.append(res["num_cpus"])
                refs[
                    task.options(name=f"d2p-build:{spec.category}/{spec.name}", **res).remote(
                        spec, Path(out), categories, int(res["num_cpus"]), force, timeout, token
                    )
                ] = spec
            log.info(
                "build: %d scenes submitted to Ray (%s)",
                len(refs),
                ", ".join(f"{k}={v:g}" for k, v in ray.cluster_resources().items() if k in ("CPU", "GPU")),
            )
            outcomes, pending = [], list(refs)
            try:
                # scenes at a time, for the ETA: the cluster's CPUs over a scene's ask
                parallel = max(1, int(ray.cluster_resources().get("CPU", 1) // max(1.0, max(cpus, default=1))))
                with BuildProgress(specs, Path(out), parallel=parallel, desc="build (ray)") as progress:
                    while pending:
                        done, pending = ray.wait(pending, num_returns=1)
                        for ref in done:
                            spec = refs[ref]
                            try:
                                outcomes.append(ray.get(ref))
                            except ray.exceptions.RayError as exc:  # retries spent, or the task could not run
                                outcomes.append(
                                    SceneOutcome(
                                        spec.name,
                                        spec.category,
                                        "failed",
                                        "-",
                                        f"{type(exc).__name__}: {str(exc).splitlines()[0]}",
                                        0.0,
                                        "?",
                                    )
                                )
                            progress.finished(outcomes[-1])
            except KeyboardInterrupt:
                for ref in pending:
                    ray.cancel(ref, force=True)  # every scene stays resumable: its finished stages are kept
                raise
            return outcomes
    finally:
        (Path(out) / token).unlink(missing_ok=True)
