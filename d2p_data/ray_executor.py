"""Ray as an executor: joining a cluster (or starting a local one) and mapping a function over
items as Ray tasks. `build --executor ray` (build/ray.py) and `d2p-eval run --executor ray`
use it; nothing here knows about scenes or stages.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .errors import MissingDependencyError
from .log import get_logger

log = get_logger(__name__)

# A task whose worker dies (killed, out of memory, node lost) is run again this many times.
MAX_RETRIES = 3
# Small GEMMs in many processes: one BLAS thread each, as the local executors do.
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def ray_module():
    try:
        import ray
    except ImportError:
        raise MissingDependencyError("--executor ray needs Ray", hint="pip install -e '.[ray]'") from None
    return ray


@contextlib.contextmanager
def ray_session(address: str | None) -> Iterator[Any]:
    """Connect to a cluster (address: auto, HOST:PORT, ray://...; None: RAY_ADDRESS, else a
    local one on this machine), or use the one this process already joined; leave it as found."""
    ray = ray_module()
    if ray.is_initialized():
        yield ray
        return
    ray.init(
        address=address,
        include_dashboard=False,
        log_to_driver=False,
        logging_level="WARNING",
        runtime_env={"env_vars": _WORKER_ENV},
    )
    try:
        yield ray
    finally:
        ray.shutdown()


def map_on_ray(fn: Callable, items: Iterable, *args, num_cpus: float = 1.0) -> Iterator[Any]:
    """fn(item, *args) for every item as Ray tasks (in the session this process joined),
    results in the items' order."""
    ray = ray_module()
    if not ray.is_initialized():
        raise RuntimeError("map_on_ray runs inside ray_session")
    task = ray.remote(max_retries=MAX_RETRIES, num_cpus=num_cpus)(fn)
    shared = [ray.put(a) for a in args]
    refs = [task.remote(item, *shared) for item in items]
    for ref in refs:
        yield ray.get(ref)
