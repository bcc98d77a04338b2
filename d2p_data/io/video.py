"""Video probing and streaming decode with PyAV (timestamps, display rotation, errors).

Frames come out one at a time with their presentation time in seconds, so memory does not
grow with the video and variable frame rate videos are handled by time, not by index.

A stream can also be cut into segments at IDR keyframes (`split_at_keyframes`) and the
segments decoded side by side: FFmpeg's frame threads keep only about 1.3 of 2 cores busy on
H.264, while independent single-threaded decoders keep both busy, and give the same pixels.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..parallel import available_cores
from .colour import ColourTags, check_supported, has_dolby_vision, hdr_to_sdr, read_tags, swscale_matrix

# Planar formats whose first plane is the 8-bit luma: read it without any conversion.
_LUMA_FIRST = {"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21", "gray"}
# ... and those whose first plane is 10-bit luma in 16-bit words (HDR phone video): its top 8 bits.
_LUMA10_FIRST = {"yuv420p10le", "yuv422p10le", "yuv444p10le", "p010le"}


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
    first_time_s: float | None = None
    """Presentation time (s) of the first frame, the origin of every frame's time (None where
    the first frame has no timestamp)."""
    colour: ColourTags | None = None
    """Transfer, primaries, matrix and range the stream declares (io/colour.py)."""


@dataclass(frozen=True)
class Segment:
    """A run of the stream in decode order that decodes on its own: from an IDR keyframe (or
    the stream's start, None) up to, not including, the next segment's keyframe (or the end,
    None). Both are packet presentation timestamps in the stream's time base."""

    start_pts: int | None = None
    stop_pts: int | None = None
    start_s: float | None = None
    """start_pts in seconds, computed as a frame's time is (no frame of the segment is earlier)."""
    stop_s: float | None = None
    """stop_pts in seconds (every frame of the segment is earlier)."""


WHOLE_STREAM = Segment()


class UnsplittableStream(Exception):
    """A segment cannot be shown to give what one decoder from the start gives (a frame
    without a timestamp, a keyframe not found again, frames out of order or missing): decode
    the stream as one segment instead."""


@dataclass
class DecodedFrame:
    index: int
    time_s: float
    frame: object  # av.VideoFrame; kept opaque so callers need not import av

    def luma(self) -> np.ndarray:
        """(H, W) luma, a view on the decoder buffer where the format allows it: uint8, or the
        10-bit codes in uint16 for 10-bit formats."""
        frame = self.frame
        if frame.format.name in _LUMA_FIRST:  # type: ignore[attr-defined]
            plane = frame.planes[0]  # type: ignore[attr-defined]
            buf = np.frombuffer(plane, np.uint8)
            return buf.reshape(plane.height, plane.line_size)[:, : plane.width]
        if frame.format.name in _LUMA10_FIRST:  # uint16 words: frames.sharpness samples, then shifts
            plane = frame.planes[0]  # type: ignore[attr-defined]
            return np.frombuffer(plane, np.uint16).reshape(plane.height, plane.line_size // 2)[:, : plane.width]
        return frame.to_ndarray(format="gray")  # type: ignore[attr-defined]

    def bgr(self, width: int, height: int, colour: ColourTags | None = None) -> np.ndarray:
        """(height, width, 3) uint8 BGR, scaled by swscale with area averaging; HDR converted to
        SDR BT.709 (io/colour.py), an untagged stream read with the matrix its size implies."""
        frame = self.frame
        if colour is not None and colour.hdr:
            signal = frame.reformat(
                width=width,
                height=height,
                format="rgb48le",
                interpolation="AREA",  # type: ignore[attr-defined]
                src_colorspace=swscale_matrix(colour),
                src_color_range=1 if colour.range_used == "tv" else 2,
            ).to_ndarray()
            return np.ascontiguousarray(hdr_to_sdr(signal, colour)[..., ::-1])
        if colour is not None and colour.matrix == "unknown" and colour.matrix_used != "smpte170m":
            # swscale's default for an untagged stream is BT.601, right for SD only
            return frame.reformat(
                width=width,
                height=height,
                format="bgr24",
                interpolation="AREA",  # type: ignore[attr-defined]
                src_colorspace=swscale_matrix(colour),
            ).to_ndarray()
        if (width, height) == (frame.width, frame.height):  # type: ignore[attr-defined]
            return frame.to_ndarray(format="bgr24")  # type: ignore[attr-defined]
        return frame.reformat(width=width, height=height, format="bgr24", interpolation="AREA").to_ndarray()  # type: ignore[attr-defined]


# A display matrix holds any angle; frames are turned by right angles only (a 45 deg turn would
# need resampling and a crop that changes the camera). Rounding of a stored matrix stays far below.
RIGHT_ANGLE_TOLERANCE_DEG = 0.5


def _normalise_rotation(degrees: float, path: Path) -> int:
    quarters = round(degrees / 90.0)
    if abs(degrees - 90.0 * quarters) > RIGHT_ANGLE_TOLERANCE_DEG:
        raise InputError(
            f"its display matrix turns the picture by {degrees:g} degrees, not a right angle; only 0, "
            "90, 180 and 270 are applied",
            path=path,
            hint="re-encode the video upright (or with a right-angle rotation)",
        )
    return int(quarters) % 4 * 90


# Opening a container decodes its first frames to fill in the streams' parameters (1080p: 25 ms,
# for the probe and again for every segment); nothing here reads those before decoding, and a
# decoder learns the pixel format from its own first frame, with the same pixels. (Where a
# container declares no streams before probing, MPEG-TS, FFmpeg leaves the option unused.)
_SKIP_PROBE_DECODING = {"skip_frame": "all"}


def _open(path: Path):
    import av

    if not path.exists():
        raise InputError("no such file", path=path, hint="check the path")
    if path.is_dir():
        raise InputError("is a folder, not a video", path=path)
    try:
        return av.open(str(path), mode="r", metadata_errors="ignore", options=_SKIP_PROBE_DECODING)
    except av.error.FFmpegError as exc:
        raise InputError(
            f"cannot be read as a video ({exc.strerror or exc})",
            path=path,
            hint="the file is not a video, or its container is corrupt or truncated",
        ) from None


def probe_video(path: Path) -> VideoInfo:
    """Open the container, check it has a decodable video stream, read its properties.

    A file probed before in this process, unchanged since (same size, modification time and
    inode), is not opened again: ingest checks a source before the frames stage reads it."""
    path = Path(path)
    try:
        stat = path.stat()
    except OSError:
        return _probe(path)  # _open names the problem
    return _probe_cached(path, stat.st_size, stat.st_mtime_ns, stat.st_ino)


@functools.lru_cache(maxsize=16)
def _probe_cached(path: Path, size: int, mtime_ns: int, inode: int) -> VideoInfo:
    return _probe(path)


def _probe(path: Path) -> VideoInfo:
    import av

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
            raise InputError(
                "video stream holds no decodable frame", path=path, hint="the file is corrupt or truncated"
            )
        rotation = _normalise_rotation(first.rotation or 0, path)
        colour = read_tags(first, stream.codec_context)
        check_supported(colour, has_dolby_vision(first), path)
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
            first_time_s=_time_of(first.pts, stream),
            colour=colour,
        )
    finally:
        container.close()


def _time_of(pts: int | None, stream) -> float | None:
    return pts * float(stream.time_base) if pts is not None and stream.time_base else None


def iter_frames(
    path: Path, segment: Segment = WHOLE_STREAM, *, t0: float | None = None, threads: int | None = None, stop=None
) -> Iterator[DecodedFrame]:
    """Decode the frames of `segment` (default: all) in presentation order, each with its time
    (s) relative to t0 (default: the first decoded frame) and its index within the segment.

    threads: decoder threads (default: the available cores). stop: an optional
    threading.Event that ends the decode early. Raises InputError when decoding fails part-way
    (a corrupt or truncated file); in a segment, UnsplittableStream (see there)."""
    import av

    path = Path(path)
    container = _open(path)
    whole = segment == WHOLE_STREAM
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"  # frame + slice threads
        # One decoding thread per usable core: FFmpeg's automatic count (cores + 1) was ~15%
        # slower on 2 cores, where the extra thread only competes with the others.
        stream.codec_context.thread_count = threads or available_cores()
        fallback_rate = float(stream.average_rate) if stream.average_rate else 30.0
        if segment.start_pts is not None:
            container.seek(segment.start_pts, stream=stream, backward=True)
        index = sent = 0
        last_pts: int | None = None

        def timed(frame) -> DecodedFrame:
            nonlocal t0, index, last_pts
            ts = frame.pts if frame.pts is not None else frame.dts
            # the same arithmetic as a Segment's start_s / stop_s, so windows compare exactly
            t = _time_of(ts, stream)
            if t is None:
                if not whole:
                    raise UnsplittableStream(f"{path}: a frame has no timestamp")
                t = index / fallback_rate
            if not whole:
                # A decoder started mid-stream that must guess how far frames are reordered
                # (no bitstream restriction in the SPS) may emit one early or drop one: what
                # one decoder from the start gives is then not assured.
                if last_pts is not None and ts <= last_pts:
                    raise UnsplittableStream(f"{path}: frames of a segment came out of order")
                last_pts = ts
            if t0 is None:
                t0 = t
            index += 1
            return DecodedFrame(index=index - 1, time_s=t - t0, frame=frame)

        def complete() -> None:
            # A segment from a keyframe on gives one frame per packet: fewer means the fresh
            # decoder dropped one that a decoder from the start would have shown.
            if segment.start_pts is not None and index != sent:
                raise UnsplittableStream(f"{path}: a segment gave {index} frames for {sent} packets")

        # Seeking lands on a keyframe at or before the segment's (the demuxer's index may count
        # in decode time); packets before the segment's own keyframe are skipped undecoded.
        # A segment whose first or next keyframe never shows up would lose or repeat frames.
        started = segment.start_pts is None
        try:
            for packet in container.demux(stream):
                if stop is not None and stop.is_set():
                    return
                is_key = packet.is_keyframe and packet.pts is not None
                if not started:
                    started = is_key and packet.pts == segment.start_pts
                    if not started and is_key and packet.pts > segment.start_pts:
                        raise UnsplittableStream(f"{path}: seeking passed the segment's keyframe")
                    if not started:
                        continue
                if is_key and packet.pts == segment.stop_pts:
                    for frame in stream.codec_context.decode(None):  # flush the frames held back
                        yield timed(frame)
                    complete()
                    return
                sent += packet.size > 0
                for frame in packet.decode():
                    yield timed(frame)
            if not started or segment.stop_pts is not None:
                raise UnsplittableStream(f"{path}: the stream ended before the segment's bounds")
            complete()
        except av.error.FFmpegError as exc:
            where = "" if whole else f" of the part from {segment.start_s or 0:.1f} s"
            raise InputError(
                f"decoding failed after {index} frames{where} ({exc.strerror or exc})",
                path=path,
                hint="the file is corrupt or truncated; re-export or re-copy it",
            ) from None
    finally:
        container.close()


# Codecs whose keyframes can be checked to be instantaneous decoder refreshes (IDR), after which
# no frame references one before: decoding may start there and gives bit-identical frames. An
# open-GOP I frame or an HEVC CRA is a keyframe too, but frames after it may reference frames
# before it, so a stream is never cut there (nor in codecs this module cannot check).
_IDR_NAL_TYPES = {"h264": {5}, "hevc": {19, 20}}


def _nal_units(data: bytes, codec: str, extradata: bytes | None) -> Iterator[bytes]:
    """The NAL units of one packet: length-prefixed (MP4's avcC / hvcC configuration record,
    whose first byte is its version, 1) or Annex B start codes."""
    if extradata and extradata[0] == 1:
        where = 4 if codec == "h264" else 21  # lengthSizeMinusOne in the record
        if len(extradata) <= where:
            return
        size = (extradata[where] & 3) + 1
        pos = 0
        while pos + size < len(data):
            length = int.from_bytes(data[pos : pos + size], "big")
            pos += size
            if length == 0 or pos + length > len(data):
                return
            yield data[pos : pos + length]
            pos += length
        return
    parts = data.split(b"\x00\x00\x01")
    yield from (part.rstrip(b"\x00") for part in parts[1:] if part)


def _nal_type(nal: bytes, codec: str) -> int:
    return nal[0] & 0x1F if codec == "h264" else (nal[0] >> 1) & 0x3F


def _is_vcl(nal_type: int, codec: str) -> bool:
    return 1 <= nal_type <= 5 if codec == "h264" else nal_type < 32


def is_idr_packet(data: bytes, codec: str, extradata: bytes | None) -> bool:
    """Whether a packet's first coded slice belongs to an IDR picture."""
    for nal in _nal_units(data, codec, extradata):
        kind = _nal_type(nal, codec)
        if _is_vcl(kind, codec):
            return kind in _IDR_NAL_TYPES[codec]
    return False


def split_at_keyframes(path: Path, parts: int) -> list[Segment]:
    """Cut the stream into at most `parts` segments of about equal duration, each starting at
    an IDR keyframe, to be decoded side by side; [WHOLE_STREAM] where it cannot be cut safely
    (a codec whose keyframes cannot be checked, no index to seek in, no IDR near a cut).

    Each cut is where seeking to (k / parts) of the duration lands: the keyframe at or before
    that time, kept only when it is an IDR picture."""
    import av

    path = Path(path)
    if parts < 2:
        return [WHOLE_STREAM]
    container = _open(path)
    try:
        stream = container.streams.video[0]
        codec = stream.codec_context.name
        if codec not in _IDR_NAL_TYPES or not stream.time_base or not stream.duration:
            return [WHOLE_STREAM]
        extradata = stream.codec_context.extradata
        begin = stream.start_time or 0
        cuts: list[int] = []
        for k in range(1, parts):
            container.seek(begin + stream.duration * k // parts, stream=stream, backward=True)
            packet = next(iter(container.demux(stream)), None)
            if (
                packet is None
                or packet.pts is None
                or not packet.is_keyframe
                or packet.pts <= begin
                or not is_idr_packet(bytes(packet), codec, extradata)
            ):
                continue
            if not cuts or packet.pts > cuts[-1]:
                cuts.append(packet.pts)
        bounds: list[int | None] = [None, *cuts, None]
        return [Segment(a, b, _time_of(a, stream), _time_of(b, stream)) for a, b in zip(bounds, bounds[1:])]
    except av.error.FFmpegError:
        return [WHOLE_STREAM]  # no usable index: decode from the start, which reports any damage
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
