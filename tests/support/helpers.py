"""Test helpers: generated images and videos."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def textured(height: int, width: int, seed: int) -> np.ndarray:
    """A BGR image with detail at many scales (so sharpness differences are large)."""
    import cv2

    rng = np.random.default_rng(seed)
    image = np.zeros((height, width, 3), np.float32)
    for cells in (4, 16, 64):
        small = rng.random((max(2, height * cells // width), cells, 3)).astype(np.float32)
        image += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    image = (image - image.min()) / (image.max() - image.min())
    return (image * 255).astype(np.uint8)


def blur(image: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(image, (0, 0), sigma)


def write_av_video(
    path: Path,
    frames,
    *,
    times=None,
    fps: float = 10,
    rotation: int = 0,
    codec: str = "libx264",
    encoder_options: dict[str, str] | None = None,
) -> Path:
    """Encode BGR frames with PyAV at given presentation times (irregular times: VFR)."""
    from d2p_data.synthetic import write_video

    times = times if times is not None else [i / fps for i in range(len(frames))]
    write_video(
        path, zip(times, frames), fps=fps, rotation=rotation, crf=18, codec=codec, encoder_options=encoder_options
    )
    return path


def write_cv2_video(path: Path, frames, fps: float) -> Path:
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path
