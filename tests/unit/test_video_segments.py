"""Decoding a video as segments cut at IDR keyframes, side by side (io/video.py, frames stage):
the same frames, times and choices as one decoder, and no cut where it could change a pixel."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from d2p_data.io.video import (
    WHOLE_STREAM,
    Segment,
    is_idr_packet,
    iter_frames,
    probe_video,
    split_at_keyframes,
)
from d2p_data.stages.frames.windows import SharedWindows
from support.helpers import blur, textured, write_av_video

FPS = 10


def _panning(count: int, sharp_every: int = 0) -> list[np.ndarray]:
    """A textured pan; with sharp_every, only every n-th frame is sharp (the rest blurred by
    varying amounts, so each window has one clear winner)."""
    base = np.concatenate([textured(120, 160, 4), textured(120, 160, 5)], axis=1)
    frames = []
    for i in range(count):
        image = np.ascontiguousarray(np.roll(base, -2 * i, axis=1)[:, :160])
        if sharp_every and i % sharp_every:
            image = blur(image, 1.0 + (i % 3))
        frames.append(image)
    return frames


def _video(tmp_path: Path, name: str, frames, **encoder) -> Path:
    return write_av_video(tmp_path / name, frames, fps=FPS, encoder_options=encoder or None)


def _digests(frames) -> list[tuple[float, str]]:
    return [(f.time_s, hashlib.sha256(f.frame.to_ndarray(format="yuv420p").tobytes()).hexdigest()) for f in frames]


def _has_encoder(name: str) -> bool:
    import av

    try:
        av.codec.Codec(name, "w")
    except Exception:  # noqa: BLE001 - an FFmpeg build without it
        return False
    return True


@pytest.mark.parametrize(
    "codec, encoder",
    [
        ("libx264", {"g": "7", "x264-params": "scenecut=0"}),
        ("libx265", {"x265-params": "keyint=7:min-keyint=7:scenecut=0:open-gop=0:log-level=error"}),
    ],
    ids=["h264", "hevc"],
)
def test_segments_decode_to_the_frames_of_one_decoder(tmp_path, codec, encoder):
    if not _has_encoder(codec):
        pytest.skip(f"this FFmpeg build has no {codec} encoder")
    video = write_av_video(tmp_path / "gop7.mp4", _panning(60), fps=FPS, codec=codec, encoder_options=encoder)
    segments = split_at_keyframes(video, 4)
    assert len(segments) == 4
    assert segments[0].start_pts is None and segments[-1].stop_pts is None
    assert all(a.stop_pts == b.start_pts for a, b in zip(segments, segments[1:]))
    info = probe_video(video)
    whole = _digests(iter_frames(video))
    parts = [_digests(iter_frames(video, s, t0=info.first_time_s, threads=1)) for s in segments]
    assert all(parts) and [x for part in parts for x in part] == whole
    assert len(whole) == 60


def test_no_cut_at_a_keyframe_that_is_not_an_idr(tmp_path):
    # x264's open GOP: every keyframe after the first is an I frame that the B frames before
    # it (in display order) reference across; the container still marks it a sync sample.
    video = _video(tmp_path, "open_gop.mp4", _panning(60), g="7", **{"x264-params": "scenecut=0:open-gop=1"})
    import av

    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        keyframes = [p for p in container.demux(stream) if p.is_keyframe and p.size]
        idr = [is_idr_packet(bytes(p), "h264", stream.codec_context.extradata) for p in keyframes]
    assert len(keyframes) > 4 and idr[0] and not any(idr[1:])
    assert split_at_keyframes(video, 4) == [WHOLE_STREAM]


def test_no_cut_in_a_codec_whose_keyframes_cannot_be_checked(tmp_path):
    video = write_av_video(tmp_path / "mpeg4.mp4", _panning(40), fps=FPS, codec="mpeg4", encoder_options={"g": "5"})
    assert split_at_keyframes(video, 4) == [WHOLE_STREAM]
    assert split_at_keyframes(video, 1) == [WHOLE_STREAM]


def test_idr_is_read_from_either_framing():
    sei, idr, non_idr = b"\x06\x05\x01\x00", b"\x65\x88\x84", b"\x41\x9a\x02"
    avcc = b"\x01\x64\x00\x28\xff\xe1"  # configuration record: 4-byte lengths (0xff & 3 = 3)

    def prefixed(*nals):
        return b"".join(len(n).to_bytes(4, "big") + n for n in nals)

    assert is_idr_packet(prefixed(sei, idr), "h264", avcc)
    assert not is_idr_packet(prefixed(sei, non_idr), "h264", avcc)
    assert is_idr_packet(b"\x00\x00\x00\x01" + sei + b"\x00\x00\x01" + idr, "h264", None)
    assert not is_idr_packet(b"\x00\x00\x01" + non_idr, "h264", b"")
    hvcc = bytes([1] + [0] * 20 + [0x0F])  # lengthSizeMinusOne = 3 in byte 21
    hevc_idr, hevc_cra = bytes([19 << 1, 1, 0xAF]), bytes([21 << 1, 1, 0xAF])
    assert is_idr_packet(prefixed(bytes([39 << 1, 1, 5]), hevc_idr), "hevc", hvcc)  # a prefix SEI first
    assert not is_idr_packet(prefixed(hevc_cra), "hevc", hvcc)
    assert not is_idr_packet(b"\x00\x00\x00\x09", "h264", avcc)  # a length that overruns: no slice read


def _frames_run(cli, video: Path, out: Path, monkeypatch, cores: int, *extra) -> tuple[dict, dict[str, bytes]]:
    monkeypatch.setattr("d2p_data.stages.frames.windows.available_cores", lambda: cores)
    result = cli("frames", video, "--out", out, "--min-frames", 3, *extra)
    assert result.exit_code == 0, result.output
    index = json.loads((out / "frames.json").read_text())
    return index, {p.name: p.read_bytes() for p in sorted((out / "frames").iterdir())}


@pytest.mark.parametrize("fps_option", ["1", "0.35"], ids=["windows-of-10-frames", "windows-across-gops"])
def test_frames_stage_chooses_the_same_on_one_core_and_several(tmp_path, cli, monkeypatch, fps_option):
    # Keyframes every 7 frames cut most 10-frame windows; the sharp frame of a window is on
    # either side of a cut. At 0.35 fps a window spans several segments.
    video = _video(tmp_path, "gop7.mp4", _panning(120, sharp_every=4), g="7", **{"x264-params": "scenecut=0"})
    cuts = []
    real_split = split_at_keyframes

    def spy(path, parts):
        cuts.append(real_split(path, parts))
        return cuts[-1]

    monkeypatch.setattr("d2p_data.stages.frames.windows.split_at_keyframes", spy)
    one, one_files = _frames_run(cli, video, tmp_path / "one", monkeypatch, 1, "--fps", fps_option)
    several, several_files = _frames_run(cli, video, tmp_path / "several", monkeypatch, 3, "--fps", fps_option)
    assert cuts and len(cuts[-1]) == 12  # 4 x 3 cores: cut into 12 segments, decoded 3 at a time
    assert {k: v for k, v in one.items() if k != "source"} == {k: v for k, v in several.items() if k != "source"}
    assert one_files == several_files and len(one_files) >= 3
    assert one["decoded"] == 120


def test_a_segment_that_cannot_be_found_falls_back_to_one_decoder(tmp_path, cli, monkeypatch):
    video = _video(tmp_path, "gop7.mp4", _panning(80, sharp_every=4), g="7", **{"x264-params": "scenecut=0"})
    one, one_files = _frames_run(cli, video, tmp_path / "one", monkeypatch, 1)
    # A cut at a time that is no keyframe: the second segment never finds its start.
    bogus = [Segment(None, 3 * 1000 // FPS, None, 0.3), Segment(3 * 1000 // FPS, None, 0.3, None)]
    monkeypatch.setattr("d2p_data.stages.frames.windows.split_at_keyframes", lambda path, parts: bogus)
    fallback, fallback_files = _frames_run(cli, video, tmp_path / "fallback", monkeypatch, 2)
    assert {k: v for k, v in one.items() if k != "source"} == {k: v for k, v in fallback.items() if k != "source"}
    assert one_files == fallback_files


def test_shared_windows_are_decided_when_every_segment_that_holds_them_is_in():
    # Segments: [0, 1.5 s), [1.5 s, 3.2 s), [3.2 s, end) at 1 fps -> windows 0-1, 1-3, 3-.
    segments = [Segment(None, 1, None, 1.5), Segment(1, 2, 1.5, 3.2), Segment(2, None, 3.2, None)]
    shared = SharedWindows(segments, t0=0.0, fps=1.0)
    assert shared.add(2, [(3, 5.0, "c3")]) == []  # window 3 waits for segment 1
    assert shared.add(0, [(1, 6.0, "a1")]) == []  # window 1 too
    # Ties go to the earlier segment, in whichever order the segments finished.
    assert shared.add(1, [(1, 6.0, "b1"), (3, 5.0, "b3")]) == [(1, 6.0, "a1", 0), (3, 5.0, "b3", 1)]
    assert shared.best == {}
    later = SharedWindows(segments, t0=0.0, fps=1.0)
    later.add(1, [(1, 6.0, "b1")])
    assert later.add(0, [(1, 6.5, "a1")]) == [(1, 6.5, "a1", 0)]
