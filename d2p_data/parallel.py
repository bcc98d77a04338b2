"""How many threads this process may use, and how a thread option resolves to a count.

Thread counts never change a result (see docs/stages.md, "Reproducibility"), so they are
runtime settings: they are left out of every stage's options hash.
"""

from __future__ import annotations

import os


def available_cores() -> int:
    """Cores this process may run on: the scheduler's CPU affinity (a container, `taskset`,
    a batch job's cgroup), narrowed by SLURM_CPUS_PER_TASK when SLURM sets it. Not
    os.cpu_count(), which counts the whole machine."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # macOS, Windows
        cores = os.cpu_count() or 1
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "").strip()
    if slurm.isdigit() and int(slurm) > 0:
        cores = min(cores, int(slurm))
    return max(1, cores)


def resolve_threads(requested: int) -> int:
    """A thread option's value: a positive count capped at the available cores (more threads
    than cores only cost memory: 10000 took 3.7 GB or aborted COLMAP), 0 or -1 all of them."""
    return min(requested, available_cores()) if requested > 0 else available_cores()


def check_thread_option(value: int, name: str = "num_threads") -> None:
    """-1 or 0 (every core) or a count; resolve_threads caps a count at the cores."""
    if value < -1:
        raise ValueError(f"{name} must be -1 (all cores) or a count >= 1, got {value}")
