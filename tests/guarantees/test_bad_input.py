"""Every class of bad input: one readable line, a non-zero exit code, no scene left behind."""

from __future__ import annotations

from pathlib import Path

import pytest

from support.helpers import textured, write_av_video


@pytest.fixture(scope="module")
def good_video(tmp_path_factory) -> Path:
    frames = [textured(96, 128, i % 3) for i in range(80)]
    return write_av_video(tmp_path_factory.mktemp("v") / "good.mp4", frames, fps=10)


def _check_error(result, *needles: str, code: int = 2) -> None:
    assert result.exit_code == code, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1, result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in errors[0], errors[0]


def _no_scene_left(out: Path) -> None:
    assert not out.exists() or not any(out.rglob("scene.json")), list(out.rglob("*"))


def test_missing_path(tmp_path, cli):
    out = tmp_path / "runs"
    _check_error(cli("ingest", tmp_path / "nope.mp4", "--out", out), "nope.mp4", "no such file")
    _no_scene_left(out)


def test_directory_without_images(tmp_path, cli):
    folder = tmp_path / "empty_folder"
    folder.mkdir()
    (folder / "notes.txt").write_text("hello")
    out = tmp_path / "runs"
    _check_error(cli("ingest", folder, "--out", out), "empty_folder", "no images")
    _no_scene_left(out)


def test_file_that_is_not_a_video(tmp_path, cli):
    path = tmp_path / "holiday.mp4"
    path.write_text("this is not a video\n" * 100)
    out = tmp_path / "runs"
    _check_error(cli("ingest", path, "--out", out), "holiday.mp4", "cannot be read as a video")
    _no_scene_left(out)


@pytest.mark.parametrize("faststart", [False, True], ids=["index-at-end", "index-first"])
def test_truncated_container(tmp_path, cli, faststart):
    from d2p_data.synthetic import write_video

    whole = tmp_path / "whole.mp4"
    write_video(whole, ((i / 10, textured(96, 128, i % 3)) for i in range(80)), fps=10, faststart=faststart)
    path = tmp_path / "truncated.mp4"
    path.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    out = tmp_path / "runs"
    _check_error(cli("ingest", path, "--out", out), "truncated.mp4")
    _no_scene_left(out)


def test_corrupt_stream(tmp_path, cli, good_video):
    data = bytearray(good_video.read_bytes())
    # Keep the header, destroy most of the coded data: decoding cannot give the whole video.
    start = len(data) // 5
    data[start:] = bytes(len(data) - start)
    path = tmp_path / "corrupt.mp4"
    path.write_bytes(bytes(data))
    out = tmp_path / "runs"
    result = cli("ingest", path, "--out", out)
    _check_error(result, "corrupt.mp4")
    _no_scene_left(out)


def test_audio_only_file(tmp_path, cli):
    import av
    import numpy as np

    path = tmp_path / "voice.m4a"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("aac", rate=16000)
        for i in range(20):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate = 16000
            frame.pts = i * 1024
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    out = tmp_path / "runs"
    _check_error(cli("ingest", path, "--out", out), "voice.m4a", "no video stream")
    _no_scene_left(out)


def test_video_too_short(tmp_path, cli):
    path = write_av_video(tmp_path / "short.mp4", [textured(96, 128, 0)] * 20, fps=10)  # 2 s
    out = tmp_path / "runs"
    _check_error(cli("ingest", path, "--out", out), "short.mp4", "too short")
    _no_scene_left(out)


def test_unwritable_output_folder(tmp_path, cli, good_video):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "runs"  # a folder cannot be made inside a file (root or not)
    _check_error(cli("ingest", good_video, "--out", out), "not writable")


def test_bad_option_value(tmp_path, cli, good_video):
    result = cli("ingest", good_video, "--out", tmp_path / "runs", "--set", "frames.fps=-1")
    _check_error(result, "fps must be > 0")
    result = cli("ingest", good_video, "--out", tmp_path / "runs", "--set", "sfm.nonsense=3")
    _check_error(result, "unknown option 'nonsense'")


def test_unknown_category(tmp_path, cli, good_video):
    _check_error(cli("ingest", good_video, "--out", tmp_path / "runs", "--category", "moon"), "unknown category 'moon'")


def test_stage_on_a_folder_that_is_not_a_scene(tmp_path, cli):
    _check_error(cli("sfm", tmp_path), "not a scene folder")


def test_unknown_stage_names(tmp_path, cli, good_video):
    _check_error(cli("ingest", good_video, "--out", tmp_path / "runs", "--until", "sfmm"), "unknown stage 'sfmm'")
    _check_error(
        cli("ingest", good_video, "--out", tmp_path / "runs", "--from", "anonymize"), "unknown stage 'anonymize'"
    )


def test_options_looser_than_the_protocol(tmp_path, cli, good_video):
    """A looser limit would build a scene the package stage's validation then rejects: it is
    refused when the options are read, before any stage runs."""
    out = tmp_path / "runs"
    _check_error(
        cli("ingest", good_video, "--out", out, "--set", "gate.max_mean_error=1.5"),
        "max_mean_error must be in (0, 1] px",
        "D2P protocol",
    )
    _check_error(
        cli("ingest", good_video, "--out", out, "--set", "pairs.min_overlap=0.05"), "min_overlap must be in [0.1, 1]"
    )
    _check_error(
        cli("ingest", good_video, "--out", out, "--set", "pairs.min_covisible=5"), "min_covisible must be >= 20"
    )
    _no_scene_left(out)


def test_feature_backend_typo_and_a_renamed_option(tmp_path, cli, good_video):
    out = tmp_path / "runs"
    _check_error(
        cli("ingest", good_video, "--out", out, "--set", "sfm.feature_backend=aliked"),
        "sfm: feature_backend: expected one of",
        "'sift'",
        "'aliked_lightglue'",
    )
    _check_error(
        cli("ingest", good_video, "--out", out, "--set", "sfm.aliked_max_keypoints=1024"),
        "unknown option 'aliked_max_keypoints'",
        "aliked_lightglue.max_keypoints",
    )
    _check_error(
        cli("ingest", good_video, "--out", out, "--set", "sfm.aliked_lightglue.max_keypoints=many"),
        "sfm.aliked_lightglue.max_keypoints",
        "expected an integer",
    )
    _no_scene_left(out)
