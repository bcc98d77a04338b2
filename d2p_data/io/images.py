"""Image reading/writing. Written images carry no metadata (no EXIF, GPS or serials)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def decoded_size(path: Path) -> tuple[int, int]:
    """(width, height) after decoding the whole file: OpenCV pads a truncated JPEG with grey
    (libjpeg only warns, naming no file), PIL raises on it, and so does this."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            image.load()
            return image.size
    except (OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"image does not decode to its end ({exc})", path=path,
                         hint="the file is truncated or corrupt; replace it or remove it from the folder") from None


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


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_METADATA_CHUNKS = (b"tEXt", b"zTXt", b"iTXt", b"eXIf", b"tIME")


def _segments(data: bytes):
    """Yield (start, end, label or None) for every header segment of a JPEG or PNG file;
    label names a metadata segment (JPEG APP1..APP15 and COM: EXIF, XMP, ICC, maker notes,
    comments; PNG text/EXIF/time chunks). A JPEG's entropy-coded data after the start of
    scan is yielded last as one unlabelled span."""
    if data[:2] == b"\xff\xd8":
        yield 0, 2, None
        k = 2
        while k + 4 <= len(data) and data[k] == 0xFF:
            marker = data[k + 1]
            if marker in (0xD9, 0xDA):  # end of image, start of scan: no metadata after this
                break
            end = k + 2 + int.from_bytes(data[k + 2:k + 4], "big")
            yield k, end, f"JPEG segment 0x{marker:02X}" if 0xE1 <= marker <= 0xEF or marker == 0xFE else None
            k = end
        yield k, len(data), None
    elif data[:8] == _PNG_SIGNATURE:
        yield 0, 8, None
        k = 8
        while k + 8 <= len(data):
            end = k + 12 + int.from_bytes(data[k:k + 4], "big")
            kind = data[k + 4:k + 8]
            yield k, end, f"PNG chunk {kind.decode('latin-1')}" if kind in _PNG_METADATA_CHUNKS else None
            k = end
    else:
        yield 0, len(data), None


# Start-of-frame markers: baseline, extended, progressive, lossless (Huffman and arithmetic).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_width(data: bytes) -> int | None:
    """The width a JPEG's frame header declares (None: not a JPEG, or no frame header)."""
    if data[:2] != b"\xff\xd8":
        return None
    for start, end, _ in _segments(data):
        if end - start >= 9 and data[start] == 0xFF and data[start + 1] in _JPEG_SOF:
            return int.from_bytes(data[start + 7:start + 9], "big")
    return None


def metadata_segments(data: bytes) -> list[str]:
    """Names of the metadata segments an encoded image carries (empty: none)."""
    return [label for _, _, label in _segments(data) if label]


def strip_metadata(data: bytes) -> bytes:
    """Remove metadata segments losslessly; pixel data is not touched."""
    return b"".join(data[start:end] for start, end, label in _segments(data) if not label)
