"""Video probing and streaming decode with PyAV (timestamps, display rotation, errors).

Frames come out one at a time with their presentation time in seconds, so memory does not
grow with the video and variable frame rate videos are handled by time, not by index.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..parallel import available_cores

# Planar formats whose first plane is the 8-bit luma: read it without any conversion.
_LUMA_FIRST = {"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21", "gray"}


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    width: int
    height: int
    rotation: int
    """Counter-clockwise display rotation in degrees (0, 90, 180, 270)."""
    duration_s: float | None
    average_fps: float | None
    codec: str
    container: str
    frame_count: int | None = None
    """Frames the container's index declares (None where it has no count)."""


@dataclass
class DecodedFrame:
    index: int
    time_s: float
    frame: object  # av.VideoFrame; kept opaque so callers need not import av

    def luma(self) -> np.ndarray:
        """(H, W) uint8 luma, a view on the decoder buffer where the format allows it."""
        frame = self.frame
        if frame.format.name in _LUMA_FIRST:  # type: ignore[attr-defined]
            plane = frame.planes[0]  # type: ignore[attr-defined]
            buf = np.frombuffer(plane, np.uint8)
            return buf.reshape(plane.height, plane.line_size)[:, : plane.width]
        return frame.to_ndarray(format="gray")  # type: ignore[attr-defined]

    def bgr(self, width: int, height: int) -> np.ndarray:
        """(height, width, 3) uint8 BGR, scaled by swscale with area averaging."""
        frame = self.frame
        if (width, height) == (frame.width, frame.height):  # type: ignore[attr-defined]
            return frame.to_ndarray(format="bgr24")  # type: ignore[attr-defined]
        return frame.reformat(width=width, height=height, format="bgr24", interpolation="AREA").to_ndarray()  # type: ignore[attr-defined]


def _normalise_rotation(degrees: float) -> int:
    return int(round(degrees / 90.0)) % 4 * 90


def _open(path: Path):
    import av

    if not path.exists():
        raise InputError("no such file", path=path, hint="check the path")
    if path.is_dir():
        raise InputError("is a folder, not a video", path=path)
    try:
        return av.open(str(path), mode="r", metadata_errors="ignore")
    except av.error.FFmpegError as exc:
        raise InputError(
            f"cannot be read as a video ({exc.strerror or exc})",
            path=path,
            hint="the file is not a video, or its container is corrupt or truncated",
        ) from None


def probe_video(path: Path) -> VideoInfo:
    """Open the container, check it has a decodable video stream, read its properties."""
    import av

    path = Path(path)
    container = _open(path)
    try:
        if not container.streams.video:
            kinds = sorted({s.type for s in container.streams}) or ["no"]
            raise InputError(
                f"has no video stream ({', '.join(kinds)} streams only)",
                path=path,
                hint="give a video file, or a folder of images",
            )
        stream = container.streams.video[0]
        rotation = 0
        duration = None
        if stream.duration is not None and stream.time_base is not None:
            duration = float(stream.duration * stream.time_base)
        elif container.duration is not None:
            duration = container.duration / 1_000_000
        try:
            first = next(container.decode(stream), None)
        except av.error.FFmpegError as exc:
            raise InputError(f"video stream cannot be decoded ({exc.strerror or exc})", path=path) from None
        if first is None:
            raise InputError("video stream holds no decodable frame", path=path, hint="the file is corrupt or truncated")
        rotation = _normalise_rotation(first.rotation or 0)
        fps = float(stream.average_rate) if stream.average_rate else None
        return VideoInfo(
            path=path,
            width=first.width,
            height=first.height,
            rotation=rotation,
            duration_s=duration,
            average_fps=fps,
            codec=stream.codec_context.name,
            container=container.format.name,
            frame_count=int(stream.frames) if stream.frames and stream.frames > 0 else None,
        )
    finally:
        container.close()


def iter_frames(path: Path) -> Iterator[DecodedFrame]:
    """Decode every frame in presentation order with its time (s) relative to the first frame.

    Raises InputError when decoding fails part-way (a corrupt or truncated file)."""
    import av

    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"  # frame + slice threads
        # One decoding thread per usable core: FFmpeg's automatic count (cores + 1) was ~15%
        # slower on 2 cores, where the extra thread only competes with the others.
        stream.codec_context.thread_count = available_cores()
        time_base = float(stream.time_base) if stream.time_base else None
        fallback_rate = float(stream.average_rate) if stream.average_rate else 30.0
        t0: float | None = None
        index = 0
        try:
            for frame in container.decode(stream):
                ts = frame.pts if frame.pts is not None else frame.dts
                if ts is not None and time_base is not None:
                    t = ts * time_base
                else:
                    t = index / fallback_rate
                if t0 is None:
                    t0 = t
                yield DecodedFrame(index=index, time_s=t - t0, frame=frame)
                index += 1
        except av.error.FFmpegError as exc:
            raise InputError(
                f"decoding failed after {index} frames ({exc.strerror or exc})",
                path=path,
                hint="the file is corrupt or truncated; re-export or re-copy it",
            ) from None
    finally:
        container.close()


def sample_frames(path: Path, count: int) -> list[np.ndarray]:
    """`count` BGR frames spread evenly through a video (for benchmarks and tests)."""
    info = probe_video(Path(path))
    total = int((info.duration_s or 1) * (info.average_fps or 25))
    wanted = {int(total * (k + 1) / (count + 1)) for k in range(count)}
    frames = []
    for frame in iter_frames(Path(path)):
        if frame.index in wanted:
            frames.append(frame.bgr(info.width, info.height))
        if len(frames) == count:
            break
    return frames
