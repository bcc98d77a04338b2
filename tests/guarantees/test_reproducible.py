"""Same input, version and options -> the same package, whatever the threads or the load."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from d2p_data import parallel
from d2p_data.runner import options_hash
from d2p_data.stages import stage_by_name
from d2p_data.stages.sfm import SfmOptions
from d2p_data.stages.undistort import UndistortOptions
from support import REPO


def test_thread_counts_are_not_options_of_the_result():
    sfm = stage_by_name("sfm")
    assert options_hash(sfm, SfmOptions(num_threads=1)) == options_hash(sfm, SfmOptions(num_threads=8))
    assert options_hash(sfm, SfmOptions(seed=1)) != options_hash(sfm, SfmOptions())
    undistort = stage_by_name("undistort")
    assert options_hash(undistort, UndistortOptions(num_threads=1)) == options_hash(undistort, UndistortOptions())


def test_all_cores_means_the_cores_this_process_may_use(monkeypatch):
    monkeypatch.setattr(parallel.os, "sched_getaffinity", lambda pid: {0, 3, 5}, raising=False)
    monkeypatch.delenv("SLURM_CPUS_PER_TASK", raising=False)
    assert parallel.available_cores() == 3
    assert parallel.resolve_threads(-1) == 3 and parallel.resolve_threads(0) == 3
    assert parallel.resolve_threads(7) == 3 and parallel.resolve_threads(2) == 2  # capped at the cores
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "2")
    assert parallel.available_cores() == 2
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "")
    assert parallel.available_cores() == 3


def test_other_thread_counts_rerun_nothing(tmp_path, cli):
    out = tmp_path / "runs"
    first = cli(
        "ingest", REPO / "examples" / "orbit" / "orbit.mp4", "--out", out, "--manifest", REPO / "scene_manifest.yaml"
    )
    assert first.exit_code == 0, first.output
    again = cli(
        "ingest",
        REPO / "examples" / "orbit" / "orbit.mp4",
        "--out",
        out,
        "--manifest",
        REPO / "scene_manifest.yaml",
        "--set",
        "sfm.num_threads=1",
        "--set",
        "undistort.num_threads=1",
    )
    assert again.exit_code == 0, again.output
    for stage in ("frames", "sfm", "gate", "undistort", "pairs", "package"):
        assert f"{stage}" in again.output
    assert again.output.count("skipped") >= 7, again.output
    meta = json.loads((out / "statues" / "orbit" / "scene.json").read_text())
    assert "num_threads" not in meta["options"]["sfm"] and "num_threads" not in meta["options"]["undistort"]


def _cpu_load() -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import time\nt = time.time()\nwhile time.time() - t < 900: sum(i * i for i in range(10000))",
        ]
    )


@pytest.mark.slow
@pytest.mark.realdata
def test_kermit_rebuilt_three_times_under_load_gives_one_package(shared_data, tmp_path, cli):
    """Default threads twice and one thread once, with another process loading the CPU."""
    digests = []
    load = _cpu_load()
    try:
        for k, extra in enumerate(([], [], ["--set", "sfm.num_threads=1", "--set", "undistort.num_threads=1"])):
            out = tmp_path / f"build{k}"
            result = cli("ingest", shared_data / "sfm" / "kermit", "--out", out, "--no-anonymise", *extra)
            assert result.exit_code == 0, result.output
            state = json.loads((out / "statues" / "kermit" / "state.json").read_text())
            digests.append(state["stages"]["package"]["stats"]["sha256"])
    finally:
        load.kill()
    assert len(set(digests)) == 1, digests
