"""Previews: the small JPEGs of a scene's frames that its report shows.

The frames stage writes one for every frame it samples, from the pixels it has just decoded
(scene.previews_dir); the report copies those and scales down from a file only what has none.
Reading a 1080p JPEG back costs its entropy decoding whatever the scale (7 ms of the 9 ms a
thumbnail took), more than the report spent on everything else per frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .images import jpeg_width

PREVIEW_WIDTH = 200
"""Width (px) of a frame's preview: the report's frame strip shows them at this size."""
_QUALITY = 82

# JPEG decoding scaled by 1/2, 1/4 or 1/8 in the DCT (libjpeg): a 1080p frame's 200-px thumbnail
# decodes in a fraction of a full decode; the area resize then only goes the rest of the way.
_REDUCED = ((8, "IMREAD_REDUCED_COLOR_8"), (4, "IMREAD_REDUCED_COLOR_4"), (2, "IMREAD_REDUCED_COLOR_2"))


def scaled_to_width(image: np.ndarray, width: int) -> np.ndarray:
    """`image` scaled to `width` px wide, its aspect kept (area averaging)."""
    import cv2

    height = max(1, round(image.shape[0] * width / image.shape[1]))
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def write_preview(path: Path, image: np.ndarray, width: int = PREVIEW_WIDTH) -> bool:
    """Write `image` (BGR) scaled to `width` as a JPEG; False where it cannot be encoded."""
    import cv2

    return bool(cv2.imwrite(str(path), scaled_to_width(image, width), [cv2.IMWRITE_JPEG_QUALITY, _QUALITY]))


def read_for_preview(source: Path, width: int) -> np.ndarray | None:
    """An image file as BGR for a preview `width` wide: a JPEG decoded at the smallest DCT scale
    still at least that wide; None where it is missing or cannot be read."""
    import cv2

    try:
        data = source.read_bytes()
    except OSError:
        return None
    flag = cv2.IMREAD_COLOR
    full_width = jpeg_width(data)
    if full_width:
        flag = next((getattr(cv2, name) for factor, name in _REDUCED if full_width // factor >= width), flag)
    return cv2.imdecode(np.frombuffer(data, np.uint8), flag)
