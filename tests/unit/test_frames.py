"""frames stage: window selection, blur drop, rotation, VFR, metadata, real videos."""

from __future__ import annotations

import json

import numpy as np
import pytest

from d2p_data.stages.frames import FramesOptions, blurred_mask, sharpness
from support.helpers import blur, textured, write_av_video, write_cv2_video


def _frames_index(scene_dir):
    return json.loads((scene_dir / "frames.json").read_text())


def _shifted(base: np.ndarray, i: int) -> np.ndarray:
    return np.roll(base, shift=i, axis=1)


def test_sharpness_orders_blur_levels():
    image = textured(240, 320, 0)[..., 0]
    scores = [sharpness(blur(image, s) if s else image, 160) for s in (0, 1, 2, 4)]
    assert scores == sorted(scores, reverse=True)
    assert scores[3] < 0.2 * scores[0]


@pytest.mark.parametrize(
    "size", [(1920, 1080), (1080, 1920), (3840, 2160), (1280, 720), (1440, 1080), (1920, 1088), (1000, 700), (641, 480)]
)
def test_sharpness_samples_the_pixels_opencvs_nearest_resize_samples(size):
    """Where the sizes divide, the score slices instead of resizing: the same pixels, the same
    score to the last bit (the frames chosen must not change); elsewhere it resizes."""
    import cv2

    from d2p_data.io.images import fit_size

    w, h = size
    gray = np.random.default_rng(w * h).integers(0, 256, (h, w), dtype=np.uint8)
    tw, th = fit_size(w, h, 640)
    small = cv2.resize(gray, (tw, th), interpolation=cv2.INTER_NEAREST)
    _, std = cv2.meanStdDev(cv2.Laplacian(small, cv2.CV_16S, ksize=3))
    assert sharpness(gray, 640) == float(std[0, 0] ** 2)
    # a view with a row stride, as the decoder's luma plane is
    padded = np.zeros((h, w + 32), np.uint8)
    padded[:, :w] = gray
    assert sharpness(padded[:, :w], 640) == sharpness(gray, 640)


def test_blurred_mask_relative_and_absolute():
    opts = FramesOptions(blur_threshold=0.5, min_sharpness=20)
    mask = blurred_mask(np.array([100, 110, 90, 40, 15, 105]), opts)
    assert mask.tolist() == [False, False, False, True, True, False]


def test_picks_sharpest_frame_per_window_and_drops_blurred_window(tmp_path, cli):
    fps, seconds = 10, 8
    sharp_pos = [3, 7, 0, 9, 5, 2, 6, 4]  # index of the one sharp frame within each second
    base = textured(240, 320, 1)
    frames = []
    for k in range(seconds):
        for j in range(fps):
            image = _shifted(base, 2 * (k * fps + j))
            if k == 5:
                image = blur(image, 6.0)  # the whole second is blurred: its best frame is still soft
            elif j != sharp_pos[k]:
                image = blur(image, 2.5)
            frames.append(image)
    video = write_cv2_video(tmp_path / "known_blur.avi", frames, fps)
    out = tmp_path / "scene"
    result = cli("frames", video, "--out", out)
    assert result.exit_code == 0, result.output
    index = _frames_index(out)
    kept = {r["window"]: r for r in index["kept"]}
    assert sorted(kept) == [0, 1, 2, 3, 4, 6, 7]
    for k, record in kept.items():
        assert record["source_frame"] == k * fps + sharp_pos[k]
        assert k <= record["time_s"] < k + 1
        assert (out / "frames" / record["name"]).is_file()
    assert [r["window"] for r in index["dropped_blurred"]] == [5]
    assert index["decoded"] == fps * seconds
    assert sorted(p.name for p in (out / "frames").iterdir()) == sorted(r["name"] for r in index["kept"])
    assert "kept=7" in result.output and "dropped_blurred=1" in result.output
    # a preview of every sampled frame, the dropped one too, for the report's frame strip
    import cv2

    sampled = index["kept"] + index["dropped_blurred"]
    assert sorted(p.name for p in (out / "previews").iterdir()) == sorted(r["name"] for r in sampled)
    frame = cv2.imread(str(out / "frames" / index["kept"][0]["name"]))
    preview = cv2.imread(str(out / "previews" / index["kept"][0]["name"]))
    assert preview.shape == (150, 200, 3)  # 320 x 240 scaled to the preview width
    small = cv2.resize(frame, (200, 150), interpolation=cv2.INTER_AREA).astype(float)
    # the same picture, two JPEG encodings apart (of a noise texture, the hardest case)
    assert np.corrcoef(preview.astype(float).ravel(), small.ravel())[0, 1] > 0.95


# Phones write HEVC (iPhones, Pixels at 4K): rotation and variable frame rate are checked on both.
CODECS = {"libx264": None, "libx265": {"x265-params": "log-level=error"}}


@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("rotation", [90, 270])
def test_rotation_metadata_is_applied(tmp_path, cli, rotation, codec):
    import cv2

    frames = []
    for i in range(30):
        image = textured(120, 160, 2).copy()
        image[:20, :40] = 255  # marker in the stored top-left corner
        frames.append(image)
    video = write_av_video(
        tmp_path / "rotated.mp4", frames, fps=5, rotation=rotation, codec=codec, encoder_options=CODECS[codec]
    )
    out = tmp_path / "scene"
    result = cli("frames", video, "--out", out, "--min-frames", 3)
    assert result.exit_code == 0, result.output
    index = _frames_index(out)
    assert index["rotation"] == rotation
    image = cv2.imread(str(out / "frames" / index["kept"][0]["name"]))
    assert image.shape[:2] == (160, 120)  # displayed upright: portrait
    white = np.argwhere(image.min(axis=2) > 240)
    # 90 deg counter-clockwise moves the stored top-left corner to the bottom-left; 270 to the top-right.
    row, col = white.mean(axis=0)
    if rotation == 90:
        assert row > 120 and col < 30
    else:
        assert row < 40 and col > 90


@pytest.mark.parametrize("codec", CODECS)
def test_variable_frame_rate_is_sampled_by_time(tmp_path, cli, codec):
    # 0-2 s at 30 fps, 2-5 s at 4 fps, 5-7 s at 12 fps: windows follow time, not frame count.
    times = [i / 30 for i in range(60)] + [2 + i / 4 for i in range(12)] + [5 + i / 12 for i in range(24)]
    base = textured(120, 160, 3)
    sharp_times = {0: 0.5, 1: 1.2, 2: 2.75, 3: 3.25, 4: 4.0, 5: 5.5, 6: 6.25}
    frames = []
    for i, t in enumerate(times):
        image = _shifted(base, i)
        if not any(abs(t - s) < 1e-6 for s in sharp_times.values()):
            image = blur(image, 2.0)
        frames.append(image)
    video = write_av_video(
        tmp_path / "vfr.mp4", frames, times=times, fps=30, codec=codec, encoder_options=CODECS[codec]
    )
    out = tmp_path / "scene"
    result = cli("frames", video, "--out", out)
    assert result.exit_code == 0, result.output
    kept = {r["window"]: r["time_s"] for r in _frames_index(out)["kept"]}
    assert sorted(kept) == list(range(7))
    for window, t in kept.items():
        assert t == pytest.approx(sharp_times[window], abs=2e-3)


def test_frames_carry_no_metadata_and_are_resized(tmp_path, cli):
    from PIL import Image

    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(6):
        img = Image.fromarray(textured(300, 400, 10 + i)[..., ::-1])
        exif = Image.Exif()
        exif[0x010F] = "PhoneMaker"  # Make
        exif[0xA431] = "SERIAL-123456"  # BodySerialNumber
        exif.get_ifd(0x8825)[2] = (48.0, 51.0, 30.0)  # GPSLatitude
        img.save(folder / f"p{i}.jpg", exif=exif.tobytes())
    assert Image.open(folder / "p0.jpg").getexif()
    out = tmp_path / "scene"
    result = cli("frames", folder, "--out", out, "--max-size", 200)
    assert result.exit_code == 0, result.output
    written = sorted((out / "frames").iterdir())
    assert len(written) == 6
    for path in written:
        img = Image.open(path)
        assert max(img.size) == 200
        assert not img.getexif() and "exif" not in img.info
        assert b"SERIAL" not in path.read_bytes() and b"PhoneMaker" not in path.read_bytes()


@pytest.mark.realdata
def test_real_video_sample_5s(shared_data, tmp_path, cli):
    out = tmp_path / "scene"
    result = cli("frames", shared_data / "video" / "sample-5s.mp4", "--out", out)
    assert result.exit_code == 0, result.output
    index = _frames_index(out)
    assert index["decoded"] >= 165  # 30 fps x 5.7 s
    assert 5 <= len(index["kept"]) <= 6
    assert index["frame_size"] == [1920, 1080]
    times = [r["time_s"] for r in index["kept"]]
    assert all(int(t) == r["window"] for t, r in zip(times, index["kept"]))


@pytest.mark.realdata
def test_real_video_vtest_avi(shared_data, tmp_path, cli):
    out = tmp_path / "scene"
    result = cli("frames", shared_data / "video" / "vtest.avi", "--out", out, "--fps", 0.5)
    assert result.exit_code == 0, result.output
    index = _frames_index(out)
    assert index["decoded"] == 795
    assert len(index["kept"]) + len(index["dropped_blurred"]) == 40  # 79.5 s at 0.5 fps
    assert index["frame_size"] == [768, 576]


@pytest.mark.parametrize("angle", [45, 30])
def test_a_rotation_that_is_not_a_right_angle_is_refused(tmp_path, cli, angle):
    """Issue 39: a display matrix of 45 or 30 degrees was published unrotated as rotation 0."""
    frames = [textured(120, 160, i).copy() for i in range(30)]
    video = write_av_video(tmp_path / "tilted.mp4", frames, fps=5, rotation=angle)
    result = cli("frames", video, "--out", tmp_path / "scene", "--min-frames", 3)
    assert result.exit_code == 2, result.output
    import re

    said = re.search(r"turns the picture by (-?[\d.]+) degrees, not a right angle", result.output)
    assert said and abs(float(said.group(1)) - angle) <= 1, result.output  # the matrix's angle, as stored
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "scene" / "frames").exists()


def _heic(path, bgr: np.ndarray, orientation: int = 1) -> None:
    """A HEIC as a phone writes it: the pixels as stored, and the turn that displays them upright."""
    import pillow_heif
    from PIL import Image

    pillow_heif.register_heif_opener()
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(np.ascontiguousarray(bgr[..., ::-1])).save(path, exif=exif.tobytes(), quality=95)


def test_a_folder_of_jpeg_and_heic_photos_reads_every_one_upright(tmp_path, cli):
    """Issue 39: 19 .jpg and 10 .heic built from the 19 alone, without a word. HEIC photos are
    read (pillow-heif), their orientation honoured, and nothing of their metadata published."""
    import cv2

    from d2p_data.io.images import published_image_problems

    folder = tmp_path / "photos"
    folder.mkdir()
    originals = {}
    for i in range(12):
        image = textured(120, 160, 10 + i).copy()
        image[:20, :40] = 255  # a marker in the displayed top-left corner
        originals[f"p{i:02d}"] = image
        if i < 7:
            cv2.imwrite(str(folder / f"p{i:02d}.jpg"), image)
        elif i == 7:  # stored turned, displayed upright by orientation 6 (turn 90 deg clockwise)
            _heic(folder / f"p{i:02d}.heic", np.rot90(image, 1), orientation=6)
        else:
            _heic(folder / f"p{i:02d}.heic", image)
    out = tmp_path / "scene"
    result = cli("frames", folder, "--out", out, "--min-frames", 3, "--blur-threshold", 0)
    assert result.exit_code == 0, result.output
    index = _frames_index(out)
    kept = {r["source_name"]: r for r in index["kept"] + index["dropped_blurred"]}
    assert sorted(kept) == sorted(p.name for p in folder.iterdir())  # none left out
    for name, record in kept.items():
        path = out / "frames" / record["name"]
        if not path.exists():
            continue
        image = cv2.imread(str(path))
        assert image.shape[:2] == (120, 160), name
        assert np.abs(image.astype(float) - originals[name[:3]]).mean() < 12, name  # upright, the same picture
        assert published_image_problems(path.read_bytes(), path.name) == []


def test_a_folder_with_photos_that_are_not_read_is_refused_naming_them(tmp_path, cli):
    import cv2

    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(6):
        cv2.imwrite(str(folder / f"p{i}.jpg"), textured(120, 160, i))
    (folder / "p6.dng").write_bytes(b"II*\x00raw")
    (folder / "p7.avif").write_bytes(b"\x00\x00\x00\x1cftypavif")
    result = cli("ingest", folder, "--out", tmp_path / "runs", "--no-anonymise")
    assert result.exit_code == 2, result.output
    assert "holds 2 photos of a format d2p-data does not read (p6.dng, p7.avif)" in result.output
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("scene.json"))
