"""HDR phone video (10-bit HEVC, BT.2020, HLG or PQ) comes out as the SDR frames it was made
from: the same frames chosen, the colours within a few dE76, the source's tags recorded.

The HDR videos are made here from an SDR render with BT.2408's display-referred mapping (SDR
white = 203 cd/m2, BT.1886 gamma 2.4) and BT.2100's HLG and PQ formulas, written out again in
this file rather than taken from d2p_data/io/colour.py, so the round trip checks the module."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from support import REPO

BT709_TO_BT2020 = np.array([[0.6274, 0.3293, 0.0433], [0.0691, 0.9195, 0.0114], [0.0164, 0.0880, 0.8956]])


def _sdr_frames(count: int = 60) -> list[np.ndarray]:
    """Every 3rd frame of the bundled orbit, RGB uint8, blurred so that each 1 s window (10
    frames) has one sharp frame at a varying place: which frame a window keeps is decided by
    its sharpness, not by codec noise between equally sharp frames."""
    import av
    import cv2

    frames = []
    with av.open(str(REPO / "examples" / "orbit" / "orbit.mp4")) as container:
        for k, frame in enumerate(container.decode(video=0)):
            if k % 3 == 0:
                frames.append(frame.to_ndarray(format="rgb24"))
            if len(frames) == count:
                break
    sharp = {2, 12, 28, 31, 44, 52}  # frames the render itself did not motion-blur
    return [f if i in sharp else cv2.GaussianBlur(f, (0, 0), 1.5 + 0.1 * (i % 10)) for i, f in enumerate(frames)]


def _hlg_oetf(scene: np.ndarray) -> np.ndarray:
    a = 0.17883277
    b, c = 1 - 4 * a, 0.5 - a * np.log(4 * a)
    return np.where(
        scene <= 1 / 12, np.sqrt(3 * np.maximum(scene, 0)), a * np.log(np.maximum(12 * scene - b, 1e-12)) + c
    )


def _pq_inverse_eotf(nits: np.ndarray) -> np.ndarray:
    m1, m2 = 2610 / 16384, 2523 / 4096 * 128
    c1, c2, c3 = 3424 / 4096, 2413 / 4096 * 32, 2392 / 4096 * 32
    y = np.power(np.clip(nits / 10000.0, 0, 1), m1)
    return np.power((c1 + c2 * y) / (1 + c3 * y), m2)


def _to_hdr_signal(rgb8: np.ndarray, transfer: str) -> np.ndarray:
    """SDR RGB -> BT.2020 R'G'B' signal in [0, 1] (BT.2408: SDR white at 203 cd/m2)."""
    display = np.power(rgb8 / 255.0, 2.4) * 203.0 @ BT709_TO_BT2020.T
    if transfer == "pq":
        return _pq_inverse_eotf(display)
    # HLG: display light -> scene light through the inverse OOTF of a 1000 cd/m2 display
    gamma = 1.2
    luminance = np.maximum(display / 1000.0 @ np.array([0.2627, 0.6780, 0.0593]), 1e-12)[..., None]
    scene = display / 1000.0 * np.power(luminance, (1 - gamma) / gamma)
    return _hlg_oetf(scene)


def _write(path: Path, frames: list[np.ndarray], transfer: str | None) -> Path:
    from d2p_data.synthetic import write_tagged_video

    if transfer is None:
        return write_tagged_video(path, iter(frames), fps=10, kind="sdr", codec="libx264")
    signals = (np.rint(_to_hdr_signal(rgb, transfer) * 65535).astype(np.uint16) for rgb in frames)
    return write_tagged_video(path, signals, fps=10, kind=transfer, encoder_options={"x265-params": "log-level=error"})


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("hdr")
    frames = _sdr_frames()
    return {
        kind: _write(folder / f"{kind}.mp4", frames, None if kind == "sdr" else kind) for kind in ("sdr", "hlg", "pq")
    }


def _lab(path: Path) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imread(str(path)).astype(np.float32) / 255.0, cv2.COLOR_BGR2LAB)


def _frames_of(cli, video: Path, out: Path) -> dict:
    result = cli("frames", video, "--out", out)
    assert result.exit_code == 0, result.output
    return json.loads((out / "frames.json").read_text())


@pytest.mark.parametrize("kind, transfer", [("hlg", "arib-std-b67"), ("pq", "smpte2084")])
def test_hdr_comes_back_to_the_sdr_frames(videos, tmp_path, cli, kind, transfer):
    sdr = _frames_of(cli, videos["sdr"], tmp_path / "sdr")
    hdr = _frames_of(cli, videos[kind], tmp_path / kind)
    assert [f["time_s"] for f in hdr["kept"]] == [f["time_s"] for f in sdr["kept"]]  # the same frames chosen
    colour = hdr["colour"]
    assert (
        (colour["transfer"], colour["primaries"], colour["matrix"], colour["range"])
        == (transfer, "bt2020", "bt2020nc", "tv")
        and colour["hdr"] is True
        and "BT.2408" in colour["published"]
    )
    assert sdr["colour"]["hdr"] is False and sdr["colour"]["matrix"] == "bt709"
    differences = [
        np.median(
            np.linalg.norm(
                _lab(tmp_path / kind / "frames" / f["name"]) - _lab(tmp_path / "sdr" / "frames" / f["name"]), axis=-1
            )
        )
        for f in hdr["kept"]
    ]
    print(f"{kind}: median dE76 per frame {np.round(differences, 2).tolist()}")
    assert max(differences) < 4.0  # 4:2:0 chroma in the HDR signal: an SDR re-encode alone is 1.9 from its source


def test_hdr_decoded_as_sdr_is_what_the_conversion_fixes(videos):
    """The 'before': the same HLG frame read as plain 8-bit video is far from the SDR frame."""
    import cv2

    from d2p_data.io.video import iter_frames, probe_video

    def first(path: Path, colour) -> np.ndarray:
        dec = next(iter(iter_frames(path)))
        return dec.bgr(dec.frame.width, dec.frame.height, colour).astype(np.float32) / 255.0

    def lab(bgr):
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB)

    reference = lab(first(videos["sdr"], probe_video(videos["sdr"]).colour))
    converted = lab(first(videos["hlg"], probe_video(videos["hlg"]).colour))
    plain = lab(first(videos["hlg"], None))
    assert np.median(np.linalg.norm(converted - reference, axis=-1)) < 3.0
    assert np.median(np.linalg.norm(plain - reference, axis=-1)) > 8.0


def test_an_unsupported_hdr_combination_is_refused():
    from d2p_data.errors import InputError
    from d2p_data.io.colour import ColourTags, check_supported

    dolby_5 = ColourTags("unknown", "unknown", "unknown", "tv", "bt709", "tv")
    with pytest.raises(InputError, match="Dolby Vision without a compatible base layer"):
        check_supported(dolby_5, True, "clip.mov")
    check_supported(ColourTags("arib-std-b67", "bt2020", "bt2020nc", "tv", "bt2020nc", "tv"), True, "clip.mov")
    with pytest.raises(InputError, match="constant luminance"):
        check_supported(ColourTags("smpte2084", "bt2020", "bt2020c", "tv", "bt709", "tv"), False, "clip.mov")


def test_untagged_video_gets_the_matrix_its_size_implies():
    from d2p_data.io.colour import guessed_matrix

    assert guessed_matrix(1920, 1080) == "bt709" and guessed_matrix(3840, 2160) == "bt709"
    assert guessed_matrix(640, 480) == "smpte170m" and guessed_matrix(720, 576) == "smpte170m"


def test_the_roll_off_keeps_sdr_and_reaches_white_at_the_peak():
    from d2p_data.io.colour import KNEE, mobius

    x = np.linspace(0, 5, 501)
    y = mobius(x, 5.0)
    assert np.array_equal(y[x <= KNEE], x[x <= KNEE]) and abs(y[-1] - 1.0) < 1e-6
    assert np.all(np.diff(y) >= -1e-9) and y.max() <= 1.0


@pytest.mark.parametrize(
    "name, fmt, telemetry",
    [("IMG_0001.mov", "mov", False), ("GX010001.MP4", "mp4", True)],
    ids=["iphone-mov", "gopro-mp4"],
)
def test_phone_containers_publish_only_pixels(tmp_path, cli, name, fmt, telemetry):
    """An iPhone-like .mov (HEVC after an audio stream, location and device tags) and a
    GoPro-like .MP4 (also a timed-data stream, like GPMF telemetry, carrying the location): the
    video stream is the one decoded, and no tag or data reaches a published file."""
    from fractions import Fraction

    import av

    from support.helpers import textured

    path = tmp_path / name
    location, device = "+48.8584+002.2945+035.000/", "iPhone 15 Pro"
    with av.open(str(path), "w", format=fmt) as out:
        out.metadata.update({"location": location, "model": device, "make": "Apple"})
        audio = out.add_stream("aac", rate=8000)
        data = out.add_data_stream("bin_data") if telemetry else None
        if data is not None:
            data.time_base = Fraction(1, 10)
        video = out.add_stream("libx265", rate=10)
        video.width, video.height, video.pix_fmt = 160, 120, "yuv420p"
        video.options = {"x265-params": "log-level=error"}
        for i in range(70):
            frame = av.VideoFrame.from_ndarray(textured(120, 160, i % 4), format="bgr24")
            frame.pts = i
            for packet in video.encode(frame):
                out.mux(packet)
            sound = av.AudioFrame(format="fltp", layout="mono", samples=800)
            for plane in sound.planes:
                plane.update(bytes(plane.buffer_size))
            sound.sample_rate, sound.pts = 8000, i * 800
            for packet in audio.encode(sound):
                out.mux(packet)
            if data is not None:
                packet = av.Packet(location.encode())
                packet.stream, packet.pts, packet.dts, packet.time_base = data, i, i, Fraction(1, 10)
                out.mux(packet)
        for packet in video.encode(None):
            out.mux(packet)
        for packet in audio.encode(None):
            out.mux(packet)
    with av.open(str(path)) as check:
        kinds = [s.type for s in check.streams]
        assert kinds[0] == "audio" and "video" in kinds and ("data" in kinds) == telemetry, kinds
        assert check.metadata.get("location") == location or fmt == "mp4"
    out_dir = tmp_path / "scene"
    result = cli("frames", path, "--out", out_dir)
    assert result.exit_code == 0, result.output
    frames = json.loads((out_dir / "frames.json").read_text())
    assert len(frames["kept"]) == 7 and frames["colour"]["hdr"] is False
    for published in [*(out_dir / "frames").iterdir(), out_dir / "frames.json", out_dir / "scene.json"]:
        content = published.read_bytes()
        assert b"48.8584" not in content and device.encode() not in content and b"Apple" not in content, published
