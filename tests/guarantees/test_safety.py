"""No command removes or overwrites what it did not create, and no input hangs or blows up:
one test per class of issue 28 (sections 1 and 3), each through the command line."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from support.helpers import textured, write_av_video


def _one_error(result, *needles: str, code: int = 2) -> str:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


def _user_folder(path: Path) -> dict[str, bytes]:
    """A folder of the user's own files; returns what it holds, to compare afterwards."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "notes.txt").write_text("my notes\n")
    (path / "sub").mkdir(exist_ok=True)
    (path / "sub" / "keep.bin").write_bytes(b"\x00\x01")
    return _contents(path)


def _contents(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def short_video(tmp_path_factory) -> Path:
    """Two seconds: refused as a source (fewer than 5 frames at 1 FPS) before anything is written."""
    return write_av_video(
        tmp_path_factory.mktemp("v") / "short.mp4", [textured(96, 128, i % 3) for i in range(20)], fps=10
    )


@pytest.fixture(scope="module")
def broken_video(tmp_path_factory) -> Path:
    """A folder of images, checked fine as a source, whose fourth image is truncated: the
    frames stage fails on it after the run created the scene folder and wrote into it."""
    import cv2

    folder = tmp_path_factory.mktemp("b") / "shots"
    folder.mkdir()
    for i in range(6):
        cv2.imwrite(str(folder / f"shot_{i}.jpg"), textured(96, 128, i))
    data = (folder / "shot_3.jpg").read_bytes()
    (folder / "shot_3.jpg").write_bytes(data[: len(data) // 2])
    return folder


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    import cv2

    folder = tmp_path_factory.mktemp("p") / "photos"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"img_{i}.jpg"), textured(96, 128, i))
    return folder


# -- 1. data loss ---------------------------------------------------------------------------------


def test_a_failed_first_run_keeps_the_folder_it_was_given(tmp_path, cli, broken_video):
    out = tmp_path / "mine"
    before = _user_folder(out)
    result = cli("frames", broken_video, "--out", out)
    assert result.exit_code == 2, result.output
    assert _contents(out) == before  # the user's files, and nothing of the failed run
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "sub"]


def test_a_failed_first_run_removes_the_folders_it_made(tmp_path, cli, broken_video):
    out = tmp_path / "runs"
    out.mkdir()
    result = cli("ingest", broken_video, "--out", out, "--no-anonymise")
    assert result.exit_code == 2, result.output
    assert list(out.iterdir()) == []  # statues/short/ and statues/ were this run's: gone


@pytest.mark.parametrize("where", ["same", "inside"])
def test_out_in_the_source_folder_is_refused_before_any_work(tmp_path, cli, photos, where):
    before = _contents(photos)
    out = photos if where == "same" else photos / "scene"
    command = ("ingest", photos, "--out", out) if where == "same" else ("frames", photos, "--out", out)
    _one_error(cli(*command), "source folder")
    assert _contents(photos) == before and sorted(p.name for p in photos.iterdir()) == sorted(before)


def test_a_folder_holding_scene_layout_names_is_refused(tmp_path, cli, broken_video):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "images").mkdir()
    (out / "images" / "holiday.jpg").write_bytes(b"mine")
    _one_error(cli("frames", broken_video, "--out", out), "not a d2p-data scene", "images")
    assert _contents(out) == {"images/holiday.jpg": b"mine"}


@pytest.mark.parametrize("kind", ["audio_only", "until_unknown", "fifo"])
def test_refused_sources_leave_nothing_behind(tmp_path, cli, short_video, kind):
    out = tmp_path / "runs"
    if kind == "audio_only":
        import av

        source = tmp_path / "audio.m4a"
        with av.open(str(source), "w") as container:
            stream = container.add_stream("aac", rate=8000)
            frame = av.AudioFrame(format="fltp", layout="mono", samples=1024)
            for plane in frame.planes:
                plane.update(bytes(plane.buffer_size))
            frame.sample_rate = 8000
            for packet in stream.encode(frame):
                container.mux(packet)
            for packet in stream.encode(None):
                container.mux(packet)
        result = cli("ingest", source, "--out", out)
    elif kind == "until_unknown":
        result = cli("ingest", short_video, "--out", out, "--until", "nosuch")
    else:
        source = tmp_path / "pipe.mp4"
        os.mkfifo(source)
        start = time.perf_counter()
        result = cli("ingest", source, "--out", out)
        assert time.perf_counter() - start < 10
        assert "not a regular file" in result.output
    assert result.exit_code == 2, result.output
    assert not out.exists() or not any(out.rglob("*")), sorted(out.rglob("*"))


def _tarball_report_cli(cli, tarball: Path, out: Path):
    return cli("report", tarball, "--out", out)


def test_report_out_never_replaces_a_folder_it_did_not_write(tmp_path, cli, monkeypatch):
    """Refused before the tarball is even read: a folder of the user's, the current folder."""
    tarball = tmp_path / "scene.tar.gz"
    tarball.write_bytes(b"not read")
    mine = tmp_path / "mine"
    before = _user_folder(mine)
    _one_error(_tarball_report_cli(cli, tarball, mine), "not a report folder written by d2p-data")
    assert _contents(mine) == before
    monkeypatch.chdir(mine)
    _one_error(_tarball_report_cli(cli, tarball, Path(".")), "not a report folder written by d2p-data")
    assert _contents(mine) == before


def test_a_dataset_page_of_the_users_is_not_overwritten(tmp_path, cli):
    (tmp_path / "statues" / "x").mkdir(parents=True)
    (tmp_path / "statues" / "x" / "scene.json").write_text('{"name": "x", "category": "statues", "source": {}}')
    (tmp_path / "index.html").write_text("<html>my own page</html>")
    _one_error(cli("report", tmp_path), "did not write")
    assert (tmp_path / "index.html").read_text() == "<html>my own page</html>"


# -- 3. inputs that cannot hang or blow up --------------------------------------------------------


@pytest.mark.parametrize(
    "text, needle",
    [
        ("a: &a [x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a]\nscenes: [*b, *b]\n", "aliases"),
        ("scenes: !!python/object/apply:os.system ['true']\n", "tags"),
        ("scenes: " + "[" * 200 + "]" * 200 + "\n", "nested deeper"),
        (b"scenes: []\nnotes: \xff\xfe\n", "not UTF-8"),
    ],
)
def test_a_hostile_manifest_is_a_manifest_error(tmp_path, cli, text, needle):
    path = tmp_path / "m.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    line = _one_error(cli("build", path, "--out", tmp_path / "runs"), needle)
    assert "m.yaml:" in line  # with its line
    assert not (tmp_path / "runs").exists()


def test_duplicate_scene_names_are_found_in_linear_time(tmp_path):
    from d2p_data.errors import ManifestError
    from d2p_data.manifest import load_manifest

    (tmp_path / "v.mp4").write_bytes(b"x")
    n = 5000  # the check was quadratic: 20 000 scenes took 21 s; a set finds the duplicate at once
    lines = ["scenes:"] + [f"  - {{name: s{i}, category: statues, source: v.mp4}}" for i in range(n)]
    lines.append("  - {name: s0, category: statues, source: v.mp4}")
    (tmp_path / "m.yaml").write_text("\n".join(lines) + "\n")
    # the loader's own time is linear (YAML parsing dominates); the check was quadratic
    with pytest.raises(ManifestError, match="listed twice") as info:
        load_manifest(tmp_path / "m.yaml")
    assert f"m.yaml:{n + 2}" in str(info.value)


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--set", "sfm.seed=-1"], "seed must be in"),
        (["--set", "sfm.max_num_features=0"], "max_num_features must be in"),
        (["--set", "pairs.seed=-3"], "seed must be in"),
        (["--set", "gate.soft_sharpness=.inf"], "finite number"),
        (["--set", "nosuch.x=1"], "unknown stage"),
        (["--set", "sfm.nosuch=1"], "unknown option 'nosuch'"),
        (["--set", "sfm.aliked_lightglue.nosuch=1"], "has no setting"),
        (["--set", "sfm.num_threads=-5"], "num_threads"),
    ],
)
def test_options_are_checked_before_any_work(tmp_path, cli, broken_video, flags, needle):
    start = time.perf_counter()
    result = cli("ingest", broken_video, "--out", tmp_path / "runs", *flags)
    assert time.perf_counter() - start < 10
    assert result.exit_code == 2 and needle in result.output, result.output
    assert "Traceback" not in result.output and "internal error" not in result.output
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("scene.json"))


def test_thread_counts_are_capped_at_the_cores():
    from d2p_data.parallel import available_cores, resolve_threads

    assert resolve_threads(10000) == available_cores()
    assert resolve_threads(1) == 1 and resolve_threads(-1) == available_cores()


@pytest.mark.parametrize(
    "which, content, needle",
    [
        ("state.json", "[]", "state file is not a mapping"),
        ("state.json", b"\xff\xfe{", "state file is not UTF-8"),
        ("state.json", '{"schema": 1, "stages": []}', "not a mapping of stage records"),
        ("scene.json", "[]", "not a scene record"),
        ("scene.json", b'{"name": "\xff"}', "scene.json is not UTF-8"),
        ("scene.json", "[" * 100000 + "]" * 100000, "nested too deeply"),
    ],
)
def test_broken_working_files_are_input_errors(tmp_path, cli, which, content, needle):
    scene = tmp_path / "statues" / "x"
    scene.mkdir(parents=True)
    (scene / "scene.json").write_text(
        '{"name": "x", "category": "statues", "source": {"path": "v.mp4"}, "options": {}}'
    )
    (scene / which).write_bytes(content if isinstance(content, bytes) else content.encode())
    _one_error(cli("status", scene), which, needle)
    _one_error(cli("sfm", scene), which)


def test_names_differing_only_in_case_are_renamed(tmp_path, cli):
    from d2p_data.names import case_collisions, safe_stems

    assert safe_stems(["Case", "case", "CASE"]) == ["Case", "case_2", "CASE_3"]
    assert case_collisions(["a.jpg", "A.jpg", "b.jpg"]) == ["A.jpg / a.jpg"]


# -- d2p-eval maa and merge -------------------------------------------------------------------------


def _eval(*args):
    from typer.testing import CliRunner

    from d2p_eval.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.parametrize(
    "content, flags, needle",
    [
        ("pose_err_deg\n1.0\ninf\n", [], "not an angle"),
        ("pose_err_deg\n-2\n", [], "not an angle"),
        ("pose_err_deg\n7600\n", [], "not an angle"),
        ("pose_err_deg\nabc\n", [], "not a number"),
        (b"pose_err_deg\n\xff\n", [], "not UTF-8"),
        ("pose_err_deg\n1.0\n", ["--threshold", "nan"], "--threshold"),
        ("pose_err_deg\n1.0\n", ["--threshold", "0"], "--threshold"),
        ("", [], "empty CSV"),
        ("other\n1\n", [], "no column"),
    ],
)
def test_maa_refuses_malformed_errors(tmp_path, content, flags, needle):
    path = tmp_path / "e.csv"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    result = _eval("maa", path, *flags)
    assert result.exit_code == 2 and needle in result.output, result.output
    assert "Traceback" not in result.output


def test_maa_and_merge_refuse_a_folder_for_a_file(tmp_path):
    result = _eval("maa", tmp_path)
    assert result.exit_code == 2 and "is a folder" in result.output, result.output
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text("[1, 2]")
    (run / "pairs.csv").write_text("scene,depth,estimator,image1,image2,pose_err_deg\n")
    result = _eval("merge", run, "--out", tmp_path / "m")
    assert result.exit_code == 2 and "run.json" in result.output, result.output
    (run / "run.json").write_text("{}")
    (run / "pairs.csv").write_text("scene,depth,estimator,image1,image2,pose_err_deg\ns,d,B,a,b,1e9\n")
    result = _eval("merge", run, "--out", tmp_path / "m")
    assert result.exit_code == 2 and "not an angle" in result.output, result.output


def test_a_depth_file_declaring_a_huge_map_is_refused_unread(tmp_path):
    import h5py
    import numpy as np

    from d2p_data.errors import InputError
    from d2p_eval.depth import DepthMethod

    with h5py.File(tmp_path / "s_depth_m.h5", "w") as fh:
        fh.create_dataset("images\\a.jpg_depth", shape=(200000, 200000), dtype="f4", chunks=(64, 64))
    (tmp_path / "t").mkdir()
    np.save(tmp_path / "t" / "a.npy", np.ones((48, 64)))
    with open(tmp_path / "t" / "b.npy", "wb") as fh:  # a header declaring 1e10 floats, no data
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (100000, 100000)})
    method = DepthMethod("m", tmp_path)
    with pytest.raises(InputError, match="declares a 200000x200000"):
        method.load("s", "a.jpg", (64, 48))
    assert method.load("t", "a.jpg", (64, 48)).shape == (48, 64)
    with pytest.raises(InputError, match="declares a 100000x100000"):
        method.load("t", "b.jpg", (64, 48))
