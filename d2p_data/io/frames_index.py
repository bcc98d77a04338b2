"""frames.json, the frames stage's index of what it sampled, read and written here only.

    {"source", "kind": "video" | "images", "decoded", ("fps", "duration_s", "rotation",
     "source_size", "frame_size" for a video),
     "kept": [{"name", "window", "time_s" (video) | "source_name" (images), "size",
               "sharpness", "sharpness_rel"}, ...],
     "dropped_blurred": [... the same records ...]}

docs/scene-format.md has the long form.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from .fsutil import atomic_write_json


def write_frames_index(path: Path, index: dict) -> None:
    atomic_write_json(path, index)


def read_frames_index(path: Path) -> dict:
    """The index; an input error naming the stage to run when there is none."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no frames index", path=path, hint="run the frames stage first")
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"unreadable frames index ({exc})", path=path, hint="run the frames stage again") from None
    if not isinstance(index, dict) or not isinstance(index.get("kept"), list):
        raise InputError("the frames index lists no kept frames", path=path, hint="run the frames stage again")
    return index


def kept_frames(path: Path) -> list[dict]:
    """The kept frames' records, in order; [] when the frames stage has not run."""
    return read_frames_index(path)["kept"] if Path(path).is_file() else []


def relative_sharpness(path: Path) -> dict[str, float]:
    """Each kept frame's sharpness relative to its scene's median (1.0 where not recorded)."""
    return {r["name"]: r.get("sharpness_rel", 1.0) for r in kept_frames(path)}


def frames_by_time(path: Path) -> dict[float, str]:
    """Kept video frames by their time (s, rounded to ms)."""
    return {round(r["time_s"], 3): r["name"] for r in kept_frames(path) if "time_s" in r}


def frame_sizes(path: Path) -> dict[str, tuple[int, int]]:
    """name -> (width, height) of every kept frame in order, as the frames stage wrote it (an
    input error when the frames stage has not run)."""
    index = read_frames_index(path)
    default = index.get("frame_size")
    return {r["name"]: tuple(r.get("size") or default or (0, 0)) for r in index["kept"]}
