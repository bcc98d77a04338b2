"""Known camera poses of a scene (a JSON file beside the video) and how the built model compares.

The file: {"frames": [{"name" or "time_s", "R", "t"}, ...], "camera": {...}} with R, t the
cam_from_world pose; a frame given by its time is matched to the kept frame at that time
(frames.json). The comparison itself (a similarity alignment) is compare.py's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .compare import compare_poses
from .errors import InputError
from .io import colmap
from .io.frames_index import frames_by_time
from .io.model_files import has_binary_model
from .scene import SceneDir


def load_ground_truth(path: Path, scene: SceneDir) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Ground-truth poses (JSON: frames with name or time_s, R and t of cam_from_world) by image name."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        entries = data["frames"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise InputError(f"not a ground-truth pose file ({exc})", path=path) from None
    by_time = frames_by_time(scene.frames_index_path)
    out = {}
    for e in entries:
        R = np.asarray(e["R"], float)
        t = np.asarray(e["t"], float)
        name = e.get("name")
        if name is None and "time_s" in e:
            key = min(by_time, key=lambda k: abs(k - e["time_s"]), default=None)
            if key is not None and abs(key - e["time_s"]) < 1e-3:
                name = by_time[key]
        if name is not None:
            out[name] = (R.T, -R.T @ t)
    return out


def latest_model_dir(scene: SceneDir) -> Path | None:
    """The most finished model a scene has: published, gated, or sfm's (a rejected gate leaves
    its folder empty)."""

    for folder in (scene.sparse_dir, scene.gated_model_dir, scene.sfm_model_dir):
        if folder.is_dir() and has_binary_model(folder):
            return folder
    return None


def ground_truth_summary(scene: SceneDir, gt_path: Path) -> dict | None:
    """The poses of the published (else gated, else sfm's) model against a ground-truth file,
    aligned; None without a model, {"error": ...} when they cannot be compared."""

    model_dir = latest_model_dir(scene)
    if model_dir is None:
        return None
    est = colmap.world_from_cam_poses(colmap.read_model(model_dir))
    true = load_ground_truth(gt_path, scene)
    try:
        return compare_poses(est, true).summary()
    except ValueError as exc:
        return {"error": str(exc)}
