"""A structural check of a COLMAP binary model before pycolmap reads it.

pycolmap trusts the counts in a model's files: a `points3D.bin` of 64 bytes of 0xFF (a count
of 2^64 - 1) made it allocate without bound (4 GB in 11 s) and never return, and a 10-byte
`cameras.bin` ended in an internal IndexError. Nothing in a published scene is trusted, so
every count is checked against the bytes that remain before anything is read: every record
must fit in its file and the file must end where its last record ends. A model that passes
is one pycolmap reads in time and memory proportional to its files' sizes.

The layouts (little endian, COLMAP 3.12+ / pycolmap 4):

    cameras.bin   u64 n; n x (u32 camera_id, i32 model_id, u64 width, u64 height, f64 params[k(model)])
    images.bin    u64 n; n x (u32 image_id, f64 q[4], f64 t[3], u32 camera_id, name NUL-terminated,
                              u64 m, m x (f64 x, f64 y, u64 point3D_id))
    points3D.bin  u64 n; n x (u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 m, m x (u32 image_id, u32 idx))
    rigs.bin      u64 n; n x (u32 rig_id, u32 sensors, i32 ref_type, u32 ref_id,
                              (sensors - 1) x (i32 type, u32 id, u8 has_pose, [f64 q[4], f64 t[3]]))
    frames.bin    u64 n; n x (u32 frame_id, u32 rig_id, f64 q[4], f64 t[3], u32 m, m x (i32, u32, u64))
"""

from __future__ import annotations

import mmap
import struct
from pathlib import Path

REQUIRED = ("cameras.bin", "images.bin", "points3D.bin")
OPTIONAL = ("rigs.bin", "frames.bin")
# A name longer than this is no image name (and would make the NUL search scan the file).
_MAX_NAME = 4096


class _Malformed(Exception):
    pass


class _Reader:
    def __init__(self, data, name: str):
        self.data, self.name, self.pos = data, name, 0

    def remaining(self) -> int:
        return len(self.data) - self.pos

    def take(self, size: int, what: str) -> bytes:
        if size < 0 or size > self.remaining():
            raise _Malformed(f"{self.name}: {what} needs {size} bytes at offset {self.pos}, "
                             f"{self.remaining()} remain")
        chunk = self.data[self.pos:self.pos + size]
        self.pos += size
        return chunk

    def unpack(self, fmt: str, what: str):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt), what))

    def count(self, fmt: str, record_bytes: int, what: str) -> int:
        """A count followed by records of at least record_bytes each: it must fit."""
        (n,) = self.unpack(fmt, what)
        if record_bytes and n > self.remaining() // record_bytes:
            raise _Malformed(f"{self.name}: declares {n} {what}, but {self.remaining()} bytes hold at most "
                             f"{self.remaining() // record_bytes}")
        return n

    def skip(self, size: int, what: str) -> None:
        self.take(size, what)

    def name_string(self, what: str) -> None:
        end = self.data.find(b"\0", self.pos, self.pos + _MAX_NAME)
        if end < 0:
            raise _Malformed(f"{self.name}: {what} has no end within {_MAX_NAME} bytes at offset {self.pos}")
        self.pos = end + 1

    def done(self) -> None:
        if self.remaining():
            raise _Malformed(f"{self.name}: {self.remaining()} bytes after the last record")


def _param_count(model_id: int) -> int | None:
    import pycolmap

    try:
        name = pycolmap.CameraModelId(model_id).name
        return len(pycolmap.Camera.create_from_model_name(1, name, 1.0, 2, 2).params)
    except (ValueError, RuntimeError):
        return None


def _cameras(r: _Reader) -> None:
    for _ in range(r.count("Q", 4 + 4 + 8 + 8, "cameras")):
        _, model_id, width, height = r.unpack("IiQQ", "a camera")
        params = _param_count(model_id)
        if params is None or model_id < 0:
            raise _Malformed(f"{r.name}: unknown camera model id {model_id}")
        if not (0 < width < 1 << 20 and 0 < height < 1 << 20):
            raise _Malformed(f"{r.name}: camera size {width}x{height} is not an image size")
        r.skip(8 * params, "camera parameters")


def _images(r: _Reader) -> None:
    for _ in range(r.count("Q", 4 + 56 + 4 + 1 + 8, "images")):
        r.skip(4 + 56 + 4, "an image")
        r.name_string("an image name")
        r.skip(24 * r.count("Q", 24, "image points"), "image points")


def _points(r: _Reader) -> None:
    for _ in range(r.count("Q", 8 + 24 + 3 + 8 + 8, "points")):
        r.skip(8 + 24 + 3 + 8, "a point")
        r.skip(8 * r.count("Q", 8, "track elements"), "a track")


def _rigs(r: _Reader) -> None:
    for _ in range(r.count("Q", 16, "rigs")):
        _, sensors = r.unpack("II", "a rig")
        if sensors < 1:
            raise _Malformed(f"{r.name}: a rig without a sensor")
        r.skip(8, "a reference sensor")
        for _ in range(sensors - 1):
            r.skip(8, "a sensor")
            (has_pose,) = r.unpack("B", "a sensor pose flag")
            if has_pose:
                r.skip(56, "a sensor pose")


def _frames(r: _Reader) -> None:
    for _ in range(r.count("Q", 4 + 4 + 56 + 4, "frames")):
        r.skip(4 + 4 + 56, "a frame")
        r.skip(16 * r.count("I", 16, "frame data ids"), "frame data ids")


_WALKERS = {"cameras.bin": _cameras, "images.bin": _images, "points3D.bin": _points,
            "rigs.bin": _rigs, "frames.bin": _frames}


def check_binary_model(folder: Path) -> list[str]:
    """Problems with the binary model in `folder` (empty: pycolmap may read it)."""
    folder = Path(folder)
    problems = []
    for name in REQUIRED + OPTIONAL:
        path = folder / name
        if not path.is_file():
            if name in REQUIRED:
                problems.append(f"{name} is missing")
            continue
        size = path.stat().st_size
        if size < 8:
            problems.append(f"{name}: {size} bytes, not even a record count")
            continue
        with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            reader = _Reader(data, name)
            try:
                _WALKERS[name](reader)
                reader.done()
            except _Malformed as exc:
                problems.append(str(exc))
    return problems


def has_binary_model(folder: Path) -> bool:
    return any((Path(folder) / name).exists() for name in REQUIRED)
