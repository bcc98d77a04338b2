"""The frames stage's selection: the sharpest frame of each window of a video, decoded as one
stream or as segments cut at IDR keyframes side by side (docs/frames.md, "Decoding on every
core"); the frames chosen are the same either way."""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...io.video import WHOLE_STREAM, Segment, VideoInfo, iter_frames, split_at_keyframes
from ...parallel import available_cores


def window_of(time_s: float, fps: float) -> int:
    """The sampling window a frame at time_s (s after the first frame) belongs to."""
    return math.floor(time_s * fps + 1e-9)


class WindowSelector:
    """Keeps the sharpest frame of the current window; hands it over when the window ends."""

    def __init__(self, fps: float):
        self.fps = fps
        self.window: int | None = None
        self.best: tuple[float, object] | None = None

    def add(self, dec, score: float):
        win = window_of(dec.time_s, self.fps)
        finished = None
        if self.window is not None and win != self.window:
            finished = self.finish()
        self.window = win
        if self.best is None or score > self.best[0]:
            self.best = (score, dec)
        return finished

    def finish(self):
        if self.best is None:
            return None
        done = (self.window, self.best[0], self.best[1])
        self.best = None
        return done


@dataclass
class _Scan:
    """One segment's decode: its frame count and last frame time, the writes of the windows it
    holds alone, and the best frame of each window it may share with a neighbouring segment
    (its first and last), which is decided once every segment is in."""

    decoded: int = 0
    last_time: float = 0.0
    writes: list = field(default_factory=list)
    shared: list = field(default_factory=list)


def _scan_segment(
    source: Path,
    segment: Segment,
    fps: float,
    score,
    *,
    t0: float | None,
    threads: int,
    submit,
    bar,
    stop: threading.Event,
) -> _Scan:
    scan = _Scan()
    selector = WindowSelector(fps)
    # A segment after the first may share its first window with the one before, and one before
    # the last its last window with the one after.
    opening = segment.start_pts is not None

    def hand_over(done, closing: bool) -> None:
        nonlocal opening
        if opening or closing:
            scan.shared.append(done)
        else:
            scan.writes.append(submit(*done))
        opening = False

    for dec in iter_frames(source, segment, t0=t0, threads=threads, stop=stop):
        scan.decoded += 1
        bar.update(1)
        scan.last_time = dec.time_s
        done = selector.add(dec, score(dec.luma()))
        if done is not None:
            hand_over(done, closing=False)
    if (done := selector.finish()) is not None:
        hand_over(done, closing=segment.stop_pts is not None)
    return scan


class SharedWindows:
    """Windows cut by segment boundaries: each keeps its sharpest candidate (on a tie the
    earlier segment's, as one decoder's selector keeps the earlier frame) and is decided once
    every segment that can hold frames of it is done, so its candidate frames are let go early.

    Segment k holds only frames at or after its keyframe and before the next one, so its
    windows lie in [window of its start, window of its stop]."""

    def __init__(self, segments: list[Segment], t0: float, fps: float):
        def bound(time_s: float | None, open_end: float) -> float:
            return open_end if time_s is None else window_of(time_s - t0, fps)

        self.spans = [(bound(s.start_s, -math.inf), bound(s.stop_s, math.inf)) for s in segments]
        self.done: set[int] = set()
        self.best: dict[int, tuple[float, int, object]] = {}

    def add(self, k: int, candidates: list) -> list[tuple[int, float, object, int]]:
        """Segment k's candidates are in; returns the windows now decided, as (window, score,
        frame, segment)."""
        self.done.add(k)
        for win, score, dec in candidates:
            held = self.best.get(win)
            if held is None or score > held[0] or (score == held[0] and k < held[1]):
                self.best[win] = (score, k, dec)
        decided = []
        for win in sorted(self.best):
            if all(j in self.done for j, (lo, hi) in enumerate(self.spans) if lo <= win <= hi):
                score, j, dec = self.best.pop(win)
                decided.append((win, score, dec, j))
        return decided


def select_frames(
    source: Path, info: VideoInfo, fps: float, score, write, bar, *, split: bool = True
) -> tuple[list[dict], int, float]:
    """Decode the video, score every frame's luma plane (`score`), and hand the best of each
    window of 1/fps seconds to `write(window, score, frame, segment)`, which returns
    (segment, record) with the frame's index within its segment as `source_frame`.

    Returns the written frames' records (window order), the decoded frame count and the last
    frame's time. On several cores (and with split) the stream is cut at IDR keyframes and the
    segments are decoded side by side, one single-threaded decoder each (see io/video.py); the
    frames, their times and scores are the same as one decoder's, so the same frames are chosen."""
    cores = available_cores()
    t0 = info.first_time_s
    split = split and cores > 1 and t0 is not None
    # More segments than cores, so that uneven keyframe spacing and decoding cost still keep
    # every core busy to the end; taken in time order, so that a window cut by a boundary is
    # decided soon after its frames are decoded and few candidate frames wait at a time.
    segments = split_at_keyframes(source, 4 * cores) if split else [WHOLE_STREAM]

    # One thread a decoder while the segments outnumber the cores. The last segment is the
    # one left running alone at the end: it gets FFmpeg's frame threads on every core, which
    # take over the cores the other decoders leave (frame threads give the same pixels).
    def threads(k: int) -> int:
        return cores if k == len(segments) - 1 else max(1, cores // len(segments))

    shared = SharedWindows(segments, t0 or 0.0, fps)
    # Converting and encoding the kept frames runs on a worker thread (OpenCV and FFmpeg's
    # scaler release the GIL) while the decoders go on. The decoders wait while 2 x cores
    # frames are queued for it, so a writer slower than the decoders never lets the queue grow
    # with the video: only those, each segment's current best and the undecided shared
    # candidates are alive.
    stop = threading.Event()
    writes: list = []
    scans: dict[int, _Scan] = {}
    pending = threading.BoundedSemaphore(2 * cores)
    with (
        ThreadPoolExecutor(max_workers=1) as writer,
        ThreadPoolExecutor(max_workers=min(cores, len(segments))) as decoders,
    ):

        def submit_write(win: int, value: float, dec, k: int):
            pending.acquire()
            future = writer.submit(write, win, value, dec, k)
            future.add_done_callback(lambda _: pending.release())
            return future

        def scan(k: int) -> _Scan:
            return _scan_segment(
                source,
                segments[k],
                fps,
                score,
                t0=t0,
                threads=threads(k),
                bar=bar,
                stop=stop,
                submit=lambda win, value, dec: submit_write(win, value, dec, k),
            )

        futures = {decoders.submit(scan, k): k for k in range(len(segments))}
        try:
            for future in as_completed(futures):
                k = futures[future]
                scans[k] = future.result()
                writes.extend(scans[k].writes)
                writes.extend(submit_write(*decided) for decided in shared.add(k, scans[k].shared))
                scans[k].shared.clear()  # the candidates live on in `shared` only while undecided
        except BaseException:
            stop.set()
            raise
        written = sorted((w.result() for w in writes), key=lambda item: item[1]["window"])
    # Frame indices count from each segment's start; make them the video's.
    offsets = np.cumsum([0] + [scans[k].decoded for k in range(len(segments))]).tolist()
    records = []
    for k, record in written:
        record["source_frame"] += offsets[k]
        records.append(record)
    return records, offsets[-1], scans[len(segments) - 1].last_time
