"""frames: a video (or a folder of images) -> sharp, metadata-free frames at a fixed rate.

Reads: scene.json[source]. Writes: frames_dir, frames_index_path, and previews_dir (the
report's small copy of every sampled frame, dropped ones included; not an output the runner
checks: the report makes what is missing from the frames).

Sampling is by presentation timestamp: window k holds the frames with
k <= t * fps < k + 1, so variable frame rate videos are sampled evenly in time. In each
window the frame with the highest sharpness (variance of the Laplacian of a downscaled
luma image) is kept. A window whose best frame is still much softer than the rest of the
video (sharpness below blur_threshold x the median over windows) is dropped as blurred.
Images of a folder keep their names where d2p_data/names.py's alphabet allows, and get the
nearest safe name otherwise (the source's own name is recorded as `source_name`).

On several cores an H.264 / HEVC video is decoded as segments cut at IDR keyframes, side by
side, with the same frames chosen as one decoder's (windows.py).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ...errors import InputError
from ...io.colour import sdr_luma_lut
from ...io.frames_index import write_frames_index
from ...io.fsutil import atomic_dir, require_free_space
from ...io.images import check_no_unread_photos, decoded_size, fit_size, list_images, read_bgr, rotate_ccw, write_image
from ...io.previews import write_preview
from ...io.video import UnsplittableStream, probe_video
from ...log import get_logger, progress_bar
from ...names import safe_stems
from ...options import check_bounds
from ...scene import SceneDir
from ..base import StageResult
from .windows import select_frames

log = get_logger(__name__)
VERSION = 4  # 4: HDR converted to SDR, untagged HD read as BT.709 (io/colour.py)


@dataclass(frozen=True, kw_only=True)
class FramesOptions:
    fps: float = 1.0
    """Frames kept per second of video (one per window of 1/fps seconds)."""
    max_size: int = 1920
    """Longest side of a written frame in pixels (frames are only scaled down; 0 keeps the size)."""
    blur_threshold: float = 0.35
    """Drop a window whose sharpest frame scores below this fraction of the median window score
    (softer frames that are kept are removed by the gate only if the model needs it)."""
    min_sharpness: float = 0.0
    """Also drop frames whose absolute sharpness (Laplacian variance) is below this (0 disables)."""
    sharpness_size: int = 640
    """Longest side of the grey image the sharpness is measured on."""
    min_frames: int = 5
    """Fewest frames a scene may have; a shorter or blurrier video is rejected as input."""
    image_format: Literal["jpg", "png"] = "jpg"
    """File format of written frames: jpg or png."""
    jpeg_quality: int = 95
    """JPEG quality of written frames (1-100)."""

    def __post_init__(self) -> None:
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise ValueError(f"fps must be > 0 and finite, got {self.fps}")
        if self.image_format not in ("jpg", "png"):
            raise ValueError(f"image_format must be jpg or png, got {self.image_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.max_size < 0 or self.sharpness_size < 16 or self.min_frames < 1:
            raise ValueError("max_size must be >= 0, sharpness_size >= 16 and min_frames >= 1")
        if not 0 <= self.blur_threshold < 1:
            raise ValueError(f"blur_threshold must be in [0, 1), got {self.blur_threshold}")
        check_bounds(
            self,
            {
                "fps": (1e-3, 1000),
                "max_size": (0, 1 << 15),
                "sharpness_size": (16, 1 << 15),
                "min_frames": (1, 1 << 20),
                "min_sharpness": (0, 1e9),
            },
        )


def sharpness(gray: np.ndarray, size: int, lut: np.ndarray | None = None) -> float:
    """Variance of the Laplacian of `gray` point-sampled to a long side of `size`.

    Point sampling (not area averaging) keeps this well under a millisecond for a 1080p frame,
    so scoring every decoded frame costs little next to decoding it. Motion blur removes the
    high frequencies before sampling, so blurred frames still score lower than sharp ones."""
    import cv2

    h, w = gray.shape[:2]
    tw, th = fit_size(w, h, size)
    if (tw, th) == (w, h):
        small = gray
    elif steps := _nearest_steps(w, h, tw, th):
        small = np.ascontiguousarray(gray[:: steps[1], :: steps[0]])
    else:
        small = cv2.resize(gray, (tw, th), interpolation=cv2.INTER_NEAREST)
    if small.dtype == np.uint16:  # 10-bit luma in 16-bit words (HDR video): its top 8 bits
        small = (small >> 2).astype(np.uint8)
    if lut is not None:  # after the sampling, which picks pixels: the same as before it, on fewer
        small = lut[small]
    lap = cv2.Laplacian(small, cv2.CV_16S, ksize=3)
    _, std = cv2.meanStdDev(lap)
    return float(std[0, 0] ** 2)


@functools.lru_cache(maxsize=16)
def _nearest_steps(w: int, h: int, tw: int, th: int) -> tuple[int, int] | None:
    """Column and row steps whose slice picks exactly the pixels OpenCV's nearest-neighbour
    resize from (w, h) to (tw, th) picks, or None. Where the sizes divide, slicing gives the
    same image for a fifth less of the scoring's CPU time (every frame of a video is scored);
    whether it is the same is checked here, once per size, on images whose values are their
    own column and row indices, so OpenCV's rounding never has to be assumed."""
    import cv2

    if w % tw or h % th or max(w, h) > np.iinfo(np.uint16).max:
        return None
    sx, sy = w // tw, h // th
    cols = np.broadcast_to(np.arange(w, dtype=np.uint16), (h, w))
    rows = np.broadcast_to(np.arange(h, dtype=np.uint16)[:, None], (h, w))
    for index in (cols, rows):
        picked = cv2.resize(np.ascontiguousarray(index), (tw, th), interpolation=cv2.INTER_NEAREST)
        if not np.array_equal(picked, index[::sy, ::sx]):
            return None
    return sx, sy


def median_score(scores) -> float:
    """The median of the windows' best scores (0 for none), what blur is measured against.
    (statistics, not numpy: np.median's first call imports numpy.ma, 18 ms; same value.)"""
    import statistics

    return float(statistics.median(float(s) for s in scores)) if len(scores) else 0.0


def blurred_mask(scores: np.ndarray, opts: FramesOptions) -> np.ndarray:
    """True where a window's best frame is too soft, relative to the video and absolutely."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.size == 0:
        return np.zeros(0, bool)
    relative = scores < opts.blur_threshold * median_score(scores)
    return relative | (scores < opts.min_sharpness)


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.frames_dir, scene.frames_index_path]


def run(scene: SceneDir, opts: FramesOptions) -> StageResult:
    source = scene.source_path
    if source.is_dir():
        return _run_images(scene, source, opts)
    return _run_video(scene, source, opts)


def _frame_name(index: int, opts: FramesOptions) -> str:
    return f"frame_{index:05d}.{opts.image_format}"


def check_video_length(info, opts: FramesOptions) -> None:
    """Reject, before decoding, a video that cannot give min_frames windows."""
    if info.duration_s is not None:
        windows = math.ceil(info.duration_s * opts.fps - 1e-6)
        if windows < opts.min_frames:
            raise InputError(
                f"video is too short: {info.duration_s:.2f} s at {opts.fps:g} fps gives {windows} "
                f"frames, at least {opts.min_frames} are needed",
                path=info.path,
                hint="use a longer video, a higher --fps, or a lower min_frames",
            )


# A container's frame count may be off by a frame or two (edit lists, a last B-frame); a
# truncated file loses far more (an AVI cut in half: 391 of 795).
_FRAME_COUNT_TOLERANCE = 0.02


def check_frame_count(source: Path, decoded: int, declared: int | None) -> None:
    """A video that decodes fewer frames than its container declares is truncated."""
    if declared and decoded < (1 - _FRAME_COUNT_TOLERANCE) * declared - 1:
        raise InputError(
            f"video decodes {decoded} of the {declared} frames its container declares",
            path=source,
            hint="the file is truncated; re-copy or re-export it",
        )


def _run_video(scene: SceneDir, source: Path, opts: FramesOptions) -> StageResult:
    info = probe_video(source)
    check_video_length(info, opts)
    rotation = info.rotation
    out_w, out_h = fit_size(info.width, info.height, opts.max_size)
    if info.duration_s:
        # A JPEG at quality 95 took 0.26-0.43 bytes a pixel (the orbit demo, 1080p park
        # footage); a PNG takes under three.
        per_pixel = 0.6 if opts.image_format == "jpg" else 3.0
        require_free_space(
            scene.root, int(math.ceil(info.duration_s * opts.fps) * out_w * out_h * per_pixel), "the frames"
        )

    with atomic_dir(scene.frames_dir) as tmp, atomic_dir(scene.previews_dir) as previews:
        total = int(info.duration_s * info.average_fps) if info.duration_s and info.average_fps else None

        # HDR: the score is taken on the luma as the SDR frame will show it (io/colour.py)
        to_sdr = sdr_luma_lut(info.colour) if info.colour is not None and info.colour.hdr else None

        def score(gray: np.ndarray) -> float:
            return sharpness(gray, opts.sharpness_size, to_sdr)

        def write(win: int, value: float, dec, segment: int) -> tuple[int, dict]:
            image = rotate_ccw(dec.bgr(out_w, out_h, info.colour), rotation)
            name = _frame_name(win, opts)
            write_image(tmp / name, image, opts.jpeg_quality)
            write_preview(previews / scene.preview_path(name).name, image)
            return segment, {
                "name": name,
                "window": win,
                "time_s": round(dec.time_s, 6),
                "source_frame": dec.index,
                "sharpness": round(value, 4),
            }

        with progress_bar(desc=f"frames {source.name}", total=total, unit="frame") as bar:
            try:
                windows, decoded, last_time = select_frames(source, info, opts.fps, score, write, bar)
            except UnsplittableStream as exc:
                log.info("frames: decoding %s as one segment (%s)", source.name, exc)
                for leftover in [*tmp.iterdir(), *previews.iterdir()]:
                    leftover.unlink()
                bar.reset()
                windows, decoded, last_time = select_frames(source, info, opts.fps, score, write, bar, split=False)
        if info.duration_s and last_time + 1.0 < 0.9 * info.duration_s:
            raise InputError(
                f"video ends at {last_time:.1f} s although its header says {info.duration_s:.1f} s",
                path=source,
                hint="the file is truncated; re-copy or re-export it",
            )
        check_frame_count(source, decoded, info.frame_count)
        kept, dropped = _drop_blurred(tmp, windows, opts)
        _check_enough(source, kept, dropped, opts)
        index = {
            "source": str(source),
            "kind": "video",
            "fps": opts.fps,
            "decoded": decoded,
            "duration_s": round(last_time, 6),
            "rotation": rotation,
            "source_size": [info.width, info.height],
            "frame_size": list(_rotated(out_w, out_h, rotation)),
            "kept": kept,
            "dropped_blurred": dropped,
            "colour": info.colour.record() if info.colour else None,
        }
    write_frames_index(scene.frames_index_path, index)
    return _result(index)


def _run_images(scene: SceneDir, source: Path, opts: FramesOptions) -> StageResult:
    check_no_unread_photos(source)
    paths = list_images(source)
    if not paths:
        raise InputError("folder holds no images (jpg, png, tif, bmp, webp, heic)", path=source)
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        dup = next(s for s in stems if stems.count(s) > 1)
        raise InputError(f"two images share the name {dup!r} with different extensions", path=source)
    if len(paths) < opts.min_frames:
        raise InputError(f"folder holds {len(paths)} images, at least {opts.min_frames} are needed", path=source)
    records = []
    published = safe_stems(stems)  # the source's names may hold commas, spaces, a leading dash
    with atomic_dir(scene.frames_dir) as tmp, atomic_dir(scene.previews_dir) as previews:
        with progress_bar(desc=f"frames {source.name}", total=len(paths), unit="image") as bar:
            for i, (path, stem) in enumerate(zip(paths, published)):
                import cv2

                decoded_size(path)  # a truncated file is refused, naming it
                image = read_bgr(path)
                h, w = image.shape[:2]
                tw, th = fit_size(w, h, opts.max_size)
                if (tw, th) != (w, h):
                    image = cv2.resize(image, (tw, th), interpolation=cv2.INTER_AREA)
                score = sharpness(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), opts.sharpness_size)
                name = f"{stem}.{opts.image_format}"
                write_image(tmp / name, image, opts.jpeg_quality)
                write_preview(previews / scene.preview_path(name).name, image)
                records.append(
                    {
                        "name": name,
                        "window": i,
                        "source_name": path.name,
                        "size": [tw, th],
                        "sharpness": round(score, 4),
                    }
                )
                bar.update(1)
        kept, dropped = _drop_blurred(tmp, records, opts)
        _check_enough(source, kept, dropped, opts)
        index = {
            "source": str(source),
            "kind": "images",
            "decoded": len(paths),
            "kept": kept,
            "dropped_blurred": dropped,
        }
    write_frames_index(scene.frames_index_path, index)
    return _result(index)


def _drop_blurred(folder: Path, records: list[dict], opts: FramesOptions) -> tuple[list[dict], list[dict]]:
    scores = np.array([r["sharpness"] for r in records])
    mask = blurred_mask(scores, opts)
    median = median_score(scores)
    kept, dropped = [], []
    for record, is_blurred in zip(records, mask):
        record["sharpness_rel"] = round(record["sharpness"] / median, 4) if median > 0 else 0.0
        if is_blurred:
            (folder / record["name"]).unlink()
            dropped.append(record)
        else:
            kept.append(record)
    return kept, dropped


def _check_enough(source: Path, kept: list, dropped: list, opts: FramesOptions) -> None:
    if len(kept) < opts.min_frames:
        raise InputError(
            f"only {len(kept)} sharp frames ({len(dropped)} dropped as blurred), at least {opts.min_frames} are needed",
            path=source,
            hint="use a longer or steadier video, or lower --blur-threshold",
        )


def _rotated(w: int, h: int, rotation: int) -> tuple[int, int]:
    return (h, w) if rotation in (90, 270) else (w, h)


def _result(index: dict) -> StageResult:
    stats = {"decoded": index["decoded"], "kept": len(index["kept"]), "dropped_blurred": len(index["dropped_blurred"])}
    log.info(
        "frames: decoded %d, kept %d, dropped %d as blurred", stats["decoded"], stats["kept"], stats["dropped_blurred"]
    )
    return StageResult("done", stats)
