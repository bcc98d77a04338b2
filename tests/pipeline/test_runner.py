"""Stage runner: skip unchanged, rerun and invalidate on change, --force, --from, crash safety."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from d2p_data.ingest import ingest
from d2p_data.io.hashing import sha256_file
from d2p_data.manifest import SceneSpec
from d2p_data.scene import SceneDir
from d2p_data.state import SceneState
from support.helpers import blur, textured, write_av_video, write_cv2_video


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    base = textured(180, 240, 5)
    frames = [blur(base, 2.0) if i % 4 else base for i in range(12 * 8)]
    return write_av_video(tmp_path_factory.mktemp("v") / "clip.mp4", frames, fps=8)


def _frames_only(video: Path, out: Path, **kw):
    spec = SceneSpec(name="clip", category="statues", source=video)
    return ingest(spec, out, until="frames", **kw)


def _fingerprint(scene: SceneDir) -> dict:
    index = json.loads(scene.frames_index_path.read_text())
    files = {p.name: sha256_file(p) for p in sorted(scene.frames_dir.iterdir())}
    return {"index": index, "files": files}


def test_rerun_skips_unchanged_stage(video, tmp_path):
    first = _frames_only(video, tmp_path)
    assert [o.status for o in first.outcomes] == ["done"]
    mtime = first.scene.frames_index_path.stat().st_mtime_ns
    second = _frames_only(video, tmp_path)
    assert [(o.status, o.previous) for o in second.outcomes] == [("skipped", "done")]
    assert second.scene.frames_index_path.stat().st_mtime_ns == mtime


def test_changed_options_rerun_and_force(video, tmp_path):
    _frames_only(video, tmp_path)
    changed = _frames_only(video, tmp_path, overrides={"frames": {"fps": 2.0}})
    assert changed.outcomes[0].status == "done"
    assert changed.outcomes[0].stats["kept"] == 24
    forced = _frames_only(video, tmp_path, overrides={"frames": {"fps": 2.0}}, force=True)
    assert forced.outcomes[0].status == "done"


def test_changed_source_reruns(video, tmp_path):
    scene = _frames_only(video, tmp_path).scene
    other = write_av_video(tmp_path / "other.mp4", [textured(180, 240, 9)] * 80, fps=8)
    spec = SceneSpec(name="clip", category="statues", source=other)
    result = ingest(spec, tmp_path, until="frames")
    assert result.outcomes[0].status == "done"
    assert json.loads(scene.frames_index_path.read_text())["source"] == str(other.resolve())


def test_upstream_change_invalidates_downstream(video, tmp_path, monkeypatch):
    from d2p_data.runner import run_stages

    scene = _frames_only(video, tmp_path).scene
    state = SceneState.load(scene)
    state.set("sfm", {"status": "done", "options_hash": "x", "inputs_hash": "y"})
    _frames_only(video, tmp_path, overrides={"frames": {"fps": 2.0}})
    assert SceneState.load(scene).get("sfm") is None
    with pytest.raises(Exception, match="has not completed"):
        from d2p_data.ingest import options_from_meta

        run_stages(scene, options_from_meta(scene), select=["gate"])


def test_from_stage_reruns(video, tmp_path):
    _frames_only(video, tmp_path)
    again = _frames_only(video, tmp_path, from_stage="frames")
    assert again.outcomes[0].status == "done"


def test_failure_half_way_leaves_no_finished_output_and_rerun_matches(video, tmp_path, monkeypatch):
    clean = _fingerprint(_frames_only(video, tmp_path / "clean").scene)

    import d2p_data.stages.frames as frames_stage

    real_write = frames_stage.write_image
    calls = {"n": 0}

    def failing_write(path, image, quality):
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("simulated crash")
        real_write(path, image, quality)

    monkeypatch.setattr(frames_stage, "write_image", failing_write)
    with pytest.raises(RuntimeError):
        _frames_only(video, tmp_path / "crash")
    scene = SceneDir(tmp_path / "crash" / "statues" / "clip")
    # The scene had no finished stage, so the crash left nothing behind that looks like a scene.
    assert not scene.frames_index_path.exists() and not scene.frames_dir.exists()
    monkeypatch.setattr(frames_stage, "write_image", real_write)
    assert _fingerprint(_frames_only(video, tmp_path / "crash").scene) == clean


def test_killed_process_resumes_to_the_same_result(tmp_path):
    """SIGKILL the CLI while the frames stage writes, rerun it, compare with a clean run."""
    base = textured(240, 320, 6)
    long_video = write_cv2_video(tmp_path / "long.avi", [np.roll(base, i, axis=1) for i in range(3000)], 30)
    clean = _fingerprint(_frames_only(long_video, tmp_path / "clean").scene)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "d2p_data", "frames", str(long_video), "--out", str(out / "statues" / "clip")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline:
        temps = [p for p in (out / "statues" / "clip").glob(".frames.tmp-*") if any(p.iterdir())]
        if temps:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    scene = SceneDir(out / "statues" / "clip")
    assert temps, "the stage never started writing"
    assert not scene.frames_index_path.exists()
    assert SceneState.load(scene).get("frames")["status"] == "running"
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert not list(scene.root.glob(".*tmp-*")), "stale temporary output was not cleared"
    assert _fingerprint(scene) == clean
    assert SceneState.load(scene).get("frames")["status"] == "done"
    assert proc.returncode == -signal.SIGKILL
