"""build and d2p-eval on a Ray cluster (a local one the tests start), and the pieces of the
executors that need no cluster: the shared-storage check, the per-scene time limit, the extra."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from d2p_data.build import build_dataset
from d2p_data.build.scene import build_one
from d2p_data.manifest import SceneSpec, load_manifest
from d2p_data.scene import SceneDir
from support import REPO


def _manifest(folder: Path, shared_data: Path | None, extra: str = "") -> Path:
    shutil.copy(REPO / "examples" / "orbit" / "orbit.mp4", folder / "orbit.mp4")
    text = (
        "version: 1\nscenes:\n"
        "  - {name: orbit, category: statues, source: orbit.mp4, anonymise: false,\n"
        "     options: {frames: {fps: 0.5}}}\n"
    )
    if shared_data is not None:
        text += f"  - {{name: kermit, category: statues, source: {shared_data / 'sfm' / 'kermit'}, anonymise: false}}\n"
    (folder / "scene_manifest.yaml").write_text(text + extra)
    return folder / "scene_manifest.yaml"


def _packages(out: Path) -> dict[str, str]:
    return {
        p.parent.parent.name: json.loads((p.parent.parent / "scene.json").read_text())["stats"]["package"]["sha256"]
        for p in sorted(out.glob("*/*/dist/*.tar.gz"))
    }


# ---------------------------------------------------------------- without a cluster


def test_a_node_that_cannot_see_the_output_folder_fails_its_scene_at_once(tmp_path):
    from d2p_data.build.ray import _scene_task

    spec = SceneSpec(name="orbit", category="statues", source=REPO / "examples" / "orbit" / "orbit.mp4")
    outcome = _scene_task(spec, tmp_path, {}, 2, False, None, ".d2p-build-missing")
    assert outcome.status == "failed" and "storage every node sees" in outcome.detail
    assert not (tmp_path / "statues").exists()  # nothing was built on the wrong disk


@pytest.mark.slow
def test_a_scene_past_its_time_limit_fails_and_the_next_build_resumes_it(tmp_path):
    spec = SceneSpec(
        name="orbit", category="statues", source=REPO / "examples" / "orbit" / "orbit.mp4", anonymise=False
    )
    stopped = build_one(spec, tmp_path, {}, 2, False, timeout=1.5)
    assert stopped.status == "failed" and "time limit of 1.5 s" in stopped.detail and "resume" in stopped.detail
    state = json.loads(SceneDir(tmp_path / "statues" / "orbit").state_path.read_text())
    assert state["stages"]["frames"]["status"] == "done"  # what finished is kept
    resumed = build_one(spec, tmp_path, {}, 2, False)
    assert resumed.status == "done" and resumed.host


def test_executor_ray_without_ray_names_the_extra(tmp_path, cli, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    manifest = _manifest(tmp_path, None)
    result = cli("build", manifest, "--out", tmp_path / "runs", "--executor", "ray")
    assert result.exit_code == 3 and "pip install -e '.[ray]'" in result.output and "Traceback" not in result.output
    result = cli("build", manifest, "--out", tmp_path / "runs", "--executor", "slurm")
    assert result.exit_code == 2 and "unknown executor" in result.output


# ---------------------------------------------------------------- on a local Ray cluster


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install -e '.[ray]'")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        logging_level="WARNING",
        runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1"}},
    )
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_build(tmp_path_factory, shared_data):
    folder = tmp_path_factory.mktemp("local")
    manifest = _manifest(folder, shared_data)
    outcomes = build_dataset(load_manifest(manifest), folder / "runs", jobs=1)
    assert [o.status for o in outcomes] == ["done", "done"], outcomes
    return manifest, _packages(folder / "runs")


@pytest.mark.slow
def test_ray_build_gives_the_local_packages(ray_cluster, local_build, tmp_path):
    manifest, expected = local_build
    outcomes = build_dataset(load_manifest(manifest), tmp_path / "runs", executor="ray")
    assert [o.status for o in outcomes] == ["done", "done"], outcomes
    assert all(o.host for o in outcomes)
    assert _packages(tmp_path / "runs") == expected
    assert (tmp_path / "runs" / "index.html").is_file()
    assert not list((tmp_path / "runs").glob(".d2p-build-*"))  # the token is cleared


@pytest.mark.slow
def test_a_worker_killed_mid_scene_is_retried_and_resumes(ray_cluster, local_build, tmp_path):
    manifest, expected = local_build
    out = tmp_path / "runs"
    scene = SceneDir(out / "statues" / "orbit")
    killed = []

    def kill_during_sfm():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            try:
                state = json.loads(scene.state_path.read_text())
                if state["stages"].get("sfm", {}).get("status") == "running":
                    pid = int(scene.lock_path.read_text().split()[0])
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
            except (OSError, ValueError, KeyError, IndexError):
                pass
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_during_sfm, daemon=True)
    watcher.start()
    outcomes = build_dataset(load_manifest(manifest), out, executor="ray", scenes=["orbit"])
    watcher.join()
    assert killed, "the worker was never seen in sfm"
    assert [o.status for o in outcomes] == ["done"], outcomes
    assert _packages(out)["orbit"] == expected["orbit"]  # the retried scene equals a clean build


@pytest.mark.slow
def test_a_failing_scene_does_not_stop_the_others_on_ray(ray_cluster, tmp_path):
    (tmp_path / "broken.mp4").write_text("not a video")
    manifest = _manifest(
        tmp_path, None, "  - {name: broken, category: statues, source: broken.mp4, anonymise: false}\n"
    )
    outcomes = build_dataset(load_manifest(manifest), tmp_path / "runs", executor="ray")
    by_name = {o.scene: o for o in outcomes}
    assert by_name["orbit"].status == "done"
    assert by_name["broken"].status == "failed" and "broken.mp4" in by_name["broken"].detail


@pytest.mark.slow
def test_eval_on_ray_equals_a_local_run(ray_cluster, local_build, tmp_path):
    from d2p_eval import depth as depthmod
    from d2p_eval.evaluate import RunOptions, run

    manifest, _ = local_build
    dataset = manifest.parent / "runs" / "statues" / "orbit"
    methods = [depthmod.DepthMethod(depthmod.NONE, None), depthmod.DepthMethod(depthmod.GT, None)]
    local = run(dataset, methods, tmp_path / "local", RunOptions(estimators=("B", "H"), first=12))
    on_ray = run(dataset, methods, tmp_path / "ray", RunOptions(estimators=("B", "H"), first=12, executor="ray"))
    key = ("scene", "depth", "estimator", "image1", "image2", "pose_err_deg")
    assert len(local) == len(on_ray) > 0
    assert [tuple(r[k] for k in key) for r in local] == [tuple(r[k] for k in key) for r in on_ray]
