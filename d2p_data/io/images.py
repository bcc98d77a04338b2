"""Image reading/writing. Written images carry no metadata (no EXIF, GPS or serials)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def read_bgr(path: Path) -> np.ndarray:
    """Read an image as (H, W, 3) uint8 BGR with its EXIF orientation applied."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError("cannot be read as an image", path=path, hint="remove it or replace it")
    return image


def encode_image(image: np.ndarray, suffix: str, jpeg_quality: int = 95) -> bytes:
    """Encode to bytes; OpenCV writes pixel data only, so no metadata can leak."""
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if suffix in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(suffix, image, params)
    if not ok:
        raise InputError(f"cannot encode image as {suffix}")
    return buf.tobytes()


def write_image(path: Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    path.write_bytes(encode_image(image, path.suffix.lower(), jpeg_quality))


def fit_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """Scale (width, height) down so the long side is at most max_size (0: no limit)."""
    long_side = max(width, height)
    if max_size <= 0 or long_side <= max_size:
        return width, height
    scale = max_size / long_side
    return max(1, round(width * scale)), max(1, round(height * scale))


def rotate_ccw(image: np.ndarray, degrees: int) -> np.ndarray:
    """Apply a counter-clockwise display rotation (the container's display matrix)."""
    k = (degrees // 90) % 4
    return np.ascontiguousarray(np.rot90(image, k)) if k else image


def strip_metadata(data: bytes) -> bytes:
    """Remove metadata losslessly: JPEG APP1..APP15 and COM segments (EXIF, XMP, ICC, maker
    notes, comments), PNG tEXt/zTXt/iTXt/eXIf/tIME chunks. Pixel data is not touched."""
    if data[:2] == b"\xff\xd8":
        out = bytearray(data[:2])
        k = 2
        while k + 4 <= len(data) and data[k] == 0xFF:
            marker = data[k + 1]
            if marker == 0xDA:  # start of scan: the rest is entropy-coded data
                break
            length = int.from_bytes(data[k + 2:k + 4], "big")
            if not (0xE1 <= marker <= 0xEF or marker == 0xFE):
                out += data[k:k + 2 + length]
            k += 2 + length
        return bytes(out + data[k:])
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        out = bytearray(data[:8])
        k = 8
        while k + 8 <= len(data):
            length = int.from_bytes(data[k:k + 4], "big")
            if data[k + 4:k + 8] not in (b"tEXt", b"zTXt", b"iTXt", b"eXIf", b"tIME"):
                out += data[k:k + 12 + length]
            k += 12 + length
        return bytes(out)
    return data
