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

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .colmap._runtime import _pycolmap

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
            raise _Malformed(f"{self.name}: {what} needs {size} bytes at offset {self.pos}, {self.remaining()} remain")
        chunk = self.data[self.pos : self.pos + size]
        self.pos += size
        return chunk

    def unpack(self, fmt: str, what: str):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt), what))

    def count(self, fmt: str, record_bytes: int, what: str) -> int:
        """A count followed by records of at least record_bytes each: it must fit."""
        (n,) = self.unpack(fmt, what)
        if record_bytes and n > self.remaining() // record_bytes:
            raise _Malformed(
                f"{self.name}: declares {n} {what}, but {self.remaining()} bytes hold at most "
                f"{self.remaining() // record_bytes}"
            )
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

    pycolmap = _pycolmap()
    try:
        name = pycolmap.CameraModelId(model_id).name
        return len(pycolmap.Camera.create_from_model_name(1, name, 1.0, 2, 2).params)
    except (ValueError, RuntimeError):
        return None


NO_POINT = (1 << 64) - 1  # a keypoint without a 3D point
CAMERA_SENSOR = 0  # pycolmap.SensorType.CAMERA


@dataclass
class ModelIndex:
    """What the walk of a binary model found: every id, every reference between records and
    the byte ranges of the per-image keypoint and per-point track arrays (read as arrays,
    never one Python object per observation)."""

    cameras: list[int] = field(default_factory=list)
    images: dict[int, tuple[int, str, tuple, int, int]] = field(
        default_factory=dict
    )  # id -> camera, name, q+t, points at, count
    image_ids: list[int] = field(default_factory=list)
    point_ids: list[int] = field(default_factory=list)
    track_at: list[tuple[int, int]] = field(default_factory=list)  # (offset, length) per point
    rigs: dict[int, list[tuple[int, int, tuple | None]]] = field(default_factory=dict)  # id -> (type, id, pose)
    rig_ids: list[int] = field(default_factory=list)
    frames: list[tuple[int, int, tuple, list[tuple[int, int, int]]]] = field(default_factory=list)
    images_data: bytes = b""  # the files whose arrays are gathered
    points_data: bytes = b""


def _cameras(r: _Reader, index: ModelIndex) -> None:
    for _ in range(r.count("Q", 4 + 4 + 8 + 8, "cameras")):
        camera_id, model_id, width, height = r.unpack("IiQQ", "a camera")
        params = _param_count(model_id)
        if params is None or model_id < 0:
            raise _Malformed(f"{r.name}: unknown camera model id {model_id}")
        if not (0 < width < 1 << 20 and 0 < height < 1 << 20):
            raise _Malformed(f"{r.name}: camera size {width}x{height} is not an image size")
        r.skip(8 * params, "camera parameters")
        index.cameras.append(camera_id)


def _images(r: _Reader, index: ModelIndex) -> None:
    for _ in range(r.count("Q", 4 + 56 + 4 + 1 + 8, "images")):
        image_id, *pose, camera_id = r.unpack("I7dI", "an image")
        start = r.pos
        r.name_string("an image name")
        name = bytes(r.data[start : r.pos - 1]).decode("utf-8", "replace")
        count = r.count("Q", 24, "image points")
        index.images[image_id] = (camera_id, name, tuple(pose), r.pos, count)
        index.image_ids.append(image_id)
        r.skip(24 * count, "image points")


def _points(r: _Reader, index: ModelIndex) -> None:
    for _ in range(r.count("Q", 8 + 24 + 3 + 8 + 8, "points")):
        (point_id,) = r.unpack("Q", "a point")
        r.skip(24 + 3 + 8, "a point")
        length = r.count("Q", 8, "track elements")
        index.point_ids.append(point_id)
        index.track_at.append((r.pos, length))
        r.skip(8 * length, "a track")


def _rigs(r: _Reader, index: ModelIndex) -> None:
    for _ in range(r.count("Q", 16, "rigs")):
        rig_id, sensors = r.unpack("II", "a rig")
        if sensors < 1:
            raise _Malformed(f"{r.name}: a rig without a sensor")
        ref_type, ref_id = r.unpack("iI", "a reference sensor")
        members = [(ref_type, ref_id, None)]
        for _ in range(sensors - 1):
            kind, sensor_id = r.unpack("iI", "a sensor")
            (has_pose,) = r.unpack("B", "a sensor pose flag")
            members.append((kind, sensor_id, r.unpack("7d", "a sensor pose") if has_pose else None))
        index.rigs[rig_id] = members
        index.rig_ids.append(rig_id)


def _frames(r: _Reader, index: ModelIndex) -> None:
    for _ in range(r.count("Q", 4 + 4 + 56 + 4, "frames")):
        frame_id, rig_id, *pose = r.unpack("II7d", "a frame")
        data_ids = [r.unpack("iIQ", "a frame data id") for _ in range(r.count("I", 16, "frame data ids"))]
        index.frames.append((frame_id, rig_id, tuple(pose), data_ids))


_WALKERS = {
    "cameras.bin": _cameras,
    "images.bin": _images,
    "points3D.bin": _points,
    "rigs.bin": _rigs,
    "frames.bin": _frames,
}


def check_binary_model(folder: Path) -> list[str]:
    """Problems with the binary model in `folder` (empty: pycolmap may read it): each file's
    structure, then every reference between records (an image's camera, a track's image and
    keypoint, a frame's rig and images), named in words."""
    problems, _ = _walk(Path(folder))
    return problems


def _walk(folder: Path) -> tuple[list[str], ModelIndex]:
    problems: list[str] = []
    index = ModelIndex()
    present = []
    for name in REQUIRED + OPTIONAL:
        path = folder / name
        if not path.is_file():
            if name in REQUIRED:
                problems.append(f"{name} is missing")
            continue
        present.append(name)
        size = path.stat().st_size
        if size < 8:
            problems.append(f"{name}: {size} bytes, not even a record count")
            continue
        data = path.read_bytes()
        reader = _Reader(data, name)
        try:
            _WALKERS[name](reader, index)
            reader.done()
        except _Malformed as exc:
            problems.append(str(exc))
        if name == "images.bin":
            index.images_data = data
        elif name == "points3D.bin":
            index.points_data = data
    if not problems:
        if ("rigs.bin" in present) != ("frames.bin" in present):
            one, other = ("rigs.bin", "frames.bin") if "rigs.bin" in present else ("frames.bin", "rigs.bin")
            problems.append(f"{one} without {other}: the two come together")
        else:
            problems.extend(_references(index))
    return problems, index


def _duplicates(ids: list[int], what: str, file: str) -> list[str]:
    seen, twice = set(), []
    for i in ids:
        if i in seen:
            twice.append(i)
        seen.add(i)
    return [f"{file}: {what} {twice[0]} is listed twice"] if twice else []


def _references(index: ModelIndex) -> list[str]:
    problems = (
        _duplicates(index.cameras, "camera", "cameras.bin")
        + _duplicates(index.image_ids, "image", "images.bin")
        + _duplicates(index.point_ids, "3D point", "points3D.bin")
        + _duplicates(index.rig_ids, "rig", "rigs.bin")
        + _duplicates([f[0] for f in index.frames], "frame", "frames.bin")
    )
    if problems:
        return problems
    cameras = set(index.cameras)
    for image_id, (camera_id, name, *_rest) in index.images.items():
        if camera_id not in cameras:
            return [
                f"images.bin: image {image_id} ({name}) refers to camera {camera_id}, which cameras.bin does not hold"
            ]
    for rig_id, members in index.rigs.items():
        for kind, sensor_id, _ in members:
            if kind == CAMERA_SENSOR and sensor_id not in cameras:
                return [f"rigs.bin: rig {rig_id} holds camera {sensor_id}, which cameras.bin does not hold"]
    for frame_id, rig_id, _, data_ids in index.frames:
        if rig_id not in index.rigs:
            return [f"frames.bin: frame {frame_id} refers to rig {rig_id}, which rigs.bin does not hold"]
        rig_cameras = {sid for kind, sid, _ in index.rigs[rig_id] if kind == CAMERA_SENSOR}
        for kind, sensor_id, data_id in data_ids:
            if kind != CAMERA_SENSOR:
                continue
            if sensor_id not in rig_cameras:
                return [
                    f"frames.bin: frame {frame_id} holds an image of camera {sensor_id}, which its rig "
                    f"{rig_id} does not have"
                ]
            if data_id not in index.images:
                return [f"frames.bin: frame {frame_id} refers to image {data_id}, which images.bin does not hold"]
    return _observation_references(index)


def _gather(data, offsets: np.ndarray, width: int) -> np.ndarray:
    raw = np.frombuffer(data, np.uint8)
    return raw[offsets[:, None] + np.arange(width)]


def _element_offsets(starts: np.ndarray, counts: np.ndarray, stride: int) -> np.ndarray:
    """The byte offset of every element of arrays stored at `starts`, `counts` elements each."""
    total = int(counts.sum())
    first = np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(starts, counts) + stride * (np.arange(total) - first)


def _observation_references(index: ModelIndex) -> list[str]:
    """Every keypoint's 3D point exists, and every track element names an existing image, a
    keypoint that image has, and that keypoint names the point back."""
    ids = np.array(index.image_ids, dtype=np.int64)
    order = np.argsort(ids)
    ids = ids[order]
    infos = [index.images[i] for i in np.array(index.image_ids)[order]]
    starts = np.array([info[3] for info in infos], dtype=np.int64)
    counts = np.array([info[4] for info in infos], dtype=np.int64)
    point_ids = np.sort(np.array(index.point_ids, dtype=np.uint64))
    if counts.sum():
        at = _element_offsets(starts, counts, 24) + 16
        named = _gather(index.images_data, at, 8).copy().view("<u8").ravel()
        real = named[named != NO_POINT]
        known = np.isin(real, point_ids)
        if not known.all():
            owner = np.repeat(np.arange(len(ids)), counts)[named != NO_POINT][~known][0]
            return [
                f"images.bin: image {ids[owner]} ({infos[owner][1]}) observes 3D point {real[~known][0]}, "
                "which points3D.bin does not hold"
            ]
    if not index.track_at:
        return []
    t_starts = np.array([a for a, _ in index.track_at], dtype=np.int64)
    t_counts = np.array([n for _, n in index.track_at], dtype=np.int64)
    elements = _gather(index.points_data, _element_offsets(t_starts, t_counts, 8), 8).copy().view("<u4")
    image, keypoint = elements[:, 0].astype(np.int64), elements[:, 1].astype(np.int64)
    owner_point = np.repeat(np.array(index.point_ids, dtype=np.uint64), t_counts)
    slot = np.searchsorted(ids, image)
    found = (slot < len(ids)) & (ids[np.minimum(slot, len(ids) - 1)] == image)
    if not found.all():
        k = np.flatnonzero(~found)[0]
        return [
            f"points3D.bin: 3D point {owner_point[k]}'s track refers to image {image[k]}, which images.bin "
            "does not hold"
        ]
    if (keypoint >= counts[slot]).any():
        k = np.flatnonzero(keypoint >= counts[slot])[0]
        return [
            f"points3D.bin: 3D point {owner_point[k]}'s track refers to keypoint {keypoint[k]} of image "
            f"{image[k]} ({infos[slot[k]][1]}), which has {counts[slot[k]]}"
        ]
    back = _gather(index.images_data, starts[slot] + 24 * keypoint + 16, 8).copy().view("<u8").ravel()
    if (back != owner_point).any():
        k = np.flatnonzero(back != owner_point)[0]
        return [
            f"points3D.bin: 3D point {owner_point[k]}'s track names keypoint {keypoint[k]} of image {image[k]}, "
            f"which images.bin gives to 3D point {back[k] if back[k] != NO_POINT else 'none'}"
        ]
    return []


# The two stored copies of a pose must agree to rounding: each is written from the same doubles.
POSE_ROTATION_TOL_DEG = 1e-6
POSE_TRANSLATION_TOL = 1e-9  # relative to the pose's distance from the origin, at least 1
QUATERNION_NORM_TOL = 1e-6


@dataclass(frozen=True)
class PoseCopies:
    compared: int  # images whose pose both files store
    problems: list[str]


def pose_copies(folder: Path) -> PoseCopies:
    """images.bin stores every image's cam_from_world, frames.bin (with rigs.bin) its frame's
    rig_from_world: pycolmap 4 reads the second, older readers the first. Both must be finite
    unit-quaternion poses and agree (cam_from_world = sensor_from_rig * rig_from_world)."""
    problems, index = _walk(Path(folder))
    if problems:
        return PoseCopies(0, problems)
    bad = []
    for image_id, (_, name, pose, *_rest) in sorted(index.images.items()):
        reason = _pose_problem(pose)
        if reason:
            bad.append(f"images.bin: the pose of image {image_id} ({name}) {reason}")
    for frame_id, _, pose, _ in index.frames:
        reason = _pose_problem(pose)
        if reason:
            bad.append(f"frames.bin: the pose of frame {frame_id} {reason}")
    if bad:
        return PoseCopies(0, bad)
    compared = 0
    for frame_id, rig_id, rig_from_world, data_ids in index.frames:
        sensors = {sid: pose for kind, sid, pose in index.rigs[rig_id] if kind == CAMERA_SENSOR}
        for kind, sensor_id, image_id in data_ids:
            if kind != CAMERA_SENSOR:
                continue
            _, name, stored, *_rest = index.images[image_id]
            expected = _compose(sensors[sensor_id], rig_from_world)
            angle, shift = _pose_difference(stored, expected)
            compared += 1
            scale = max(1.0, float(np.linalg.norm(expected[4:])))
            if angle > POSE_ROTATION_TOL_DEG or shift > POSE_TRANSLATION_TOL * scale:
                bad.append(
                    f"image {image_id} ({name}): images.bin and frames.bin give poses {angle:.3g} deg and "
                    f"{shift:.3g} apart (t = ({', '.join(f'{v:.2f}' for v in stored[4:])}) against "
                    f"({', '.join(f'{v:.2f}' for v in expected[4:])}))"
                )
    return PoseCopies(compared, bad)


def _pose_problem(pose: tuple) -> str | None:
    values = np.array(pose, dtype=np.float64)
    if not np.isfinite(values).all():
        return "is not finite"
    norm = float(np.linalg.norm(values[:4]))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        return f"has a rotation quaternion of norm {norm:.6g}, not 1"
    return None


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _quat_mul(_quat_mul(q, np.concatenate([[0.0], v])), q * np.array([1, -1, -1, -1]))[1:]


def _compose(sensor_from_rig: tuple | None, rig_from_world: tuple) -> np.ndarray:
    """(q wxyz, t) of sensor_from_world; a rig's reference sensor has no pose of its own."""
    second = np.array(rig_from_world, dtype=np.float64)
    if sensor_from_rig is None:
        return second
    first = np.array(sensor_from_rig, dtype=np.float64)
    q = _quat_mul(first[:4], second[:4])
    return np.concatenate([q, _rotate(first[:4], second[4:]) + first[4:]])


def _pose_difference(a: tuple, b: np.ndarray) -> tuple[float, float]:
    qa, qb = np.array(a[:4]) / np.linalg.norm(a[:4]), b[:4] / np.linalg.norm(b[:4])
    qb = qb if qa @ qb >= 0 else -qb  # q and -q are one rotation
    # atan2 of the half-chord, not arccos of the dot product: exact to rounding for tiny angles
    angle = float(np.degrees(4 * np.arctan2(np.linalg.norm(qa - qb), np.linalg.norm(qa + qb))))
    return angle, float(np.linalg.norm(np.array(a[4:]) - b[4:]))


def has_binary_model(folder: Path) -> bool:
    return any((Path(folder) / name).exists() for name in REQUIRED)
