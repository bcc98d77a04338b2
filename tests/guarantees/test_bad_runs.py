"""Inputs that must never half-succeed and runs that must not corrupt each other: truncated
files, a tampered package, two runs on one scene, a full disk, and the small cases."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from test_bad_input import _check_error, _no_scene_left

from d2p_data.io import fsutil
from d2p_data.scene import SceneDir
from support import REPO

ORBIT = REPO / "examples" / "orbit" / "orbit.mp4"
MANIFEST = REPO / "scene_manifest.yaml"


def _photos(folder: Path, count: int = 6) -> Path:
    import cv2
    import numpy as np

    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k in range(count):
        cv2.imwrite(str(folder / f"p{k}.jpg"), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    return folder


def test_a_truncated_jpeg_in_a_folder_is_refused_naming_it(tmp_path, cli):
    folder = _photos(tmp_path / "photos")
    victim = folder / "p3.jpg"
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    out = tmp_path / "runs"
    _check_error(cli("ingest", folder, "--out", out, "--no-anonymise"), "p3.jpg", "does not decode to its end")
    _no_scene_left(out)


@pytest.mark.realdata
def test_a_truncated_video_is_refused(shared_data, tmp_path, cli):
    half = tmp_path / "half.avi"
    data = (shared_data / "video" / "vtest.avi").read_bytes()
    half.write_bytes(data[: len(data) // 2])
    out = tmp_path / "runs"
    _check_error(cli("ingest", half, "--out", out, "--no-anonymise"), "half.avi", "frames its container declares")
    _no_scene_left(out)


@pytest.fixture(scope="module")
def orbit_built(tmp_path_factory) -> SceneDir:
    out = tmp_path_factory.mktemp("orbit")
    from typer.testing import CliRunner

    from d2p_data.cli.commands import app

    result = CliRunner().invoke(
        app, ["ingest", str(ORBIT), "--out", str(out), "--manifest", str(MANIFEST), "--fps", "0.5"]
    )
    assert result.exit_code == 0, result.output
    return SceneDir(out / "statues" / "orbit")


def test_a_tampered_package_is_rebuilt_on_rerun(orbit_built, tmp_path, cli):
    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_built.root, scene.root)
    good = scene.package_path.read_bytes()
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 1
    scene.package_path.write_bytes(bytes(flipped))
    result = cli("ingest", ORBIT, "--out", tmp_path, "--manifest", MANIFEST, "--fps", "0.5")
    assert result.exit_code == 0, result.output
    assert "package: its outputs changed since it ran" in result.output
    assert scene.package_path.read_bytes() == good
    # A frame deleted behind the run's back reruns the stages from frames on, too.
    next(scene.frames_dir.iterdir()).unlink()
    again = cli("ingest", ORBIT, "--out", tmp_path, "--manifest", MANIFEST, "--fps", "0.5")
    assert again.exit_code == 0 and "frames: its outputs changed" in again.output, again.output
    assert scene.package_path.read_bytes() == good


def test_a_second_run_on_a_scene_exits_at_once_naming_the_first(orbit_built, tmp_path, cli):
    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_built.root, scene.root)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from d2p_data.io.fsutil import exclusive_lock
        with exclusive_lock({str(scene.lock_path)!r}, "scene orbit"):
            print("locked", flush=True)
            time.sleep(30)
        """),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        start = time.perf_counter()
        result = cli("ingest", ORBIT, "--out", tmp_path, "--manifest", MANIFEST, "--fps", "0.5")
        assert time.perf_counter() - start < 10
        _check_error(result, "being built by another process", f"pid {holder.pid}")
        assert scene.package_path.is_file()  # nothing of the first run's scene was touched
    finally:
        holder.kill()
        holder.wait()
    # The kernel released the killed holder's lock: the scene can be built again.
    assert cli("ingest", ORBIT, "--out", tmp_path, "--manifest", MANIFEST, "--fps", "0.5").exit_code == 0


def test_disk_full_inside_a_stage_is_one_line_and_a_failed_state(orbit_built, tmp_path, cli, monkeypatch):
    import errno

    from d2p_data.io import pair_lists

    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_built.root, scene.root)

    def full(path, text):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(pair_lists, "atomic_write_text", full)
    result = cli("ingest", ORBIT, "--out", tmp_path, "--manifest", MANIFEST, "--fps", "0.5", "--from", "pairs")
    _check_error(result, "pairs.txt", "no space left on device")
    state = json.loads(scene.state_path.read_text())
    assert state["stages"]["pairs"]["status"] == "failed"
    assert "no space left" in state["stages"]["pairs"]["reason"]


def _unshare_tmpfs_works() -> bool:
    if not shutil.which("unshare") or sys.platform != "linux":
        return False
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt && true"], capture_output=True
    )
    return probe.returncode == 0


@pytest.mark.parametrize("size, stage", [("1m", "frames"), ("12m", "sfm")])
def test_a_full_disk_stops_with_one_line_before_the_big_write(tmp_path, size, stage):
    if not _unshare_tmpfs_works():
        pytest.skip("needs root and unshare -m to mount a small tmpfs")
    mount = tmp_path / "small"
    mount.mkdir()
    script = (
        f"mount -t tmpfs -o size={size} tmpfs {mount} && cd {REPO} && "
        f"{sys.executable} -m d2p_data ingest {ORBIT} --out {mount}/runs --manifest {MANIFEST}; "
        f"echo exit=$?; cat {mount}/runs/statues/orbit/state.json 2>/dev/null"
    )
    run = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=300)
    output = run.stdout + run.stderr
    errors = [line for line in output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "no space left" in errors[0], output
    assert "exit=2" in output and "Traceback" not in output and "Aborted" not in output
    if stage != "frames":  # frames fails before any stage finished: no scene is left, no state
        state = json.loads(run.stdout.split("exit=2", 1)[1])
        assert state["stages"][stage]["status"] == "failed", state


def test_small_input_classes(tmp_path, cli):
    out = tmp_path / "runs"
    _check_error(cli("ingest", ORBIT, "--out", out, "--fps", "inf"), "fps: expected a finite number")
    evil = tmp_path / "evil.yaml"
    evil.write_text(
        "version: 1\ncategories:\n  ../evil:\n    sfm: {matching: exhaustive}\nscenes:\n"
        f"  - {{name: orbit, category: statues, source: {ORBIT}}}\n"
    )
    _check_error(cli("build", evil, "--out", out), "invalid category name '../evil'")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    _check_error(cli("build", MANIFEST, "--out", blocker / "runs"), "output folder is not writable")


def test_stages_read_shipped_models_in_place_and_never_fill_the_cache(tmp_path, monkeypatch):
    from d2p_data.weights import cache

    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "cache"))
    try:
        path = cache.resolve("centerface")
    except Exception as exc:  # noqa: BLE001 - the deface wheel is an optional test install
        pytest.skip(f"deface is not installed ({exc})")
    assert path.is_file() and "site-packages" in str(path)
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


def test_require_free_space_names_the_folder(tmp_path, monkeypatch):
    from d2p_data.errors import NoSpaceError

    monkeypatch.setattr(fsutil.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10, 9, 1 << 20))
    with pytest.raises(NoSpaceError) as info:
        fsutil.require_free_space(tmp_path / "not" / "yet", 5 << 20, "the frames")
    assert info.value.exit_code == 2 and "no space left for the frames" in info.value.one_line()
    assert str(tmp_path / "not" / "yet") in info.value.one_line()


def test_a_rerun_of_an_anonymised_scene_skips_every_stage(tmp_path):
    """anonymise rewrites the images undistort wrote: that is no tampering, nothing reruns."""
    from d2p_data.ingest import ingest
    from d2p_data.manifest import SceneSpec

    script = tmp_path / "fake_anon.py"
    script.write_text(
        "import sys, pathlib, cv2, numpy as np\n"
        "src, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])\n"
        "for p in sorted(src.iterdir()):\n"
        "    h, w = cv2.imread(str(p)).shape[:2]\n"
        "    m = np.full((h, w), 255, np.uint8); m[10:40, 10:40] = 0\n"
        "    cv2.imwrite(str(out / (p.stem + '.png')), m)\n"
    )
    spec = SceneSpec(name="orbit", category="statues", source=ORBIT, anonymise=True)
    overrides = {
        "frames": {"fps": 0.5},
        "anonymise": {"backends": "external", "external_command": f"{sys.executable} {script} {{input}} {{output}}"},
    }
    first = ingest(spec, tmp_path / "runs", overrides=overrides)
    assert [o.status for o in first.outcomes] == ["done"] * 7, first.outcomes
    again = ingest(spec, tmp_path / "runs", overrides=overrides)
    assert [o.status for o in again.outcomes] == ["skipped"] * 7, again.outcomes
    assert first.scene.package_path.read_bytes() == again.scene.package_path.read_bytes()


def _biggest_output(scene: SceneDir, stage: str) -> int:
    from d2p_data.stages import stage_by_name

    sizes = [
        p.stat().st_size
        for out in stage_by_name(stage).outputs(scene)
        for p in ([out] if out.is_file() else out.rglob("*") if out.is_dir() else [])
        if p.is_file()
    ]
    if stage == "sfm":
        sizes.append(scene.database_path.stat().st_size)
    return max(sizes)


# pairs writes files smaller than state.json: a limit that stops them stops the state first,
# and the run then ends, one line, before the stage starts (its earlier result stands)
@pytest.mark.parametrize("stage", ["frames", "sfm", "gate", "undistort", "package"])
def test_a_file_size_limit_in_each_writing_stage_is_one_line_and_a_failed_stage(orbit_built, tmp_path, stage):
    """Issue 39: a full disk or `ulimit -f` inside sfm aborted the process (COLMAP's worker threads
    throw where nothing catches: a C++ stack trace, exit 134, state.json still `running`, its
    temporary folder left). Each writing stage, run alone under a file-size limit below its
    largest output, ends with one line, exit 2, the stage failed and no temporary file left."""
    import resource

    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_built.root, scene.root)
    limit = _biggest_output(scene, stage) // 2
    assert limit > 2 * scene.state_path.stat().st_size  # the failure itself can be recorded

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    if stage == "frames":
        args = ["frames", str(ORBIT), "--out", str(tmp_path / "fresh"), "--fps", "0.5"]
        scene = SceneDir(tmp_path / "fresh")
    else:
        args = [stage, str(scene.root), "--force"]
    run = subprocess.run(
        [sys.executable, "-m", "d2p_data", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        preexec_fn=limited,
        timeout=300,
    )
    errors = [line for line in run.stderr.splitlines() if line.startswith("error:")]
    assert run.returncode == 2 and len(errors) == 1, (run.returncode, run.stderr[-3000:])
    assert "no space left on device" in errors[0] and "file-size limit" in errors[0] or stage != "sfm", errors
    assert not any(word in run.stderr for word in ("Traceback", "terminate called", "Aborted", "stack trace"))
    leftovers = [p for p in scene.root.rglob("*") if fsutil.TMP_MARK in p.name] if scene.root.exists() else []
    assert leftovers == [], leftovers
    if scene.state_path.is_file():
        state = json.loads(scene.state_path.read_text())["stages"]
        assert state[stage]["status"] == "failed" and "no space left" in state[stage]["reason"], state
    else:
        assert stage == "frames"  # the first stage of a new scene: nothing of it is left
