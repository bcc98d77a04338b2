"""Summaries for the CLI, as lines of text or as JSON documents (the library returns data; only
the CLI prints)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .compare import compare_poses
from .errors import InputError
from .scene import SceneDir
from .state import SceneState


def _stats_text(stats: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in stats.items())


def outcome_lines(result) -> list[str]:
    lines = [f"scene {result.scene.root}"]
    for o in result.outcomes:
        status = f"skipped (unchanged, {o.previous})" if o.status == "skipped" else o.status
        timing = f" in {o.seconds:.1f} s" if o.seconds else ""
        lines.append(f"  {o.stage:<10} {status}{timing}: {_stats_text(o.stats)}")
        if o.reason:
            lines.append(f"  {'':<10} reason: {o.reason}")
    return lines


def outcomes_document(result) -> dict:
    """ingest --json: the scene, every stage's outcome, the verdict and the report."""
    rejected = result.rejected
    return {"scene": str(result.scene.root),
            "stages": [{"stage": o.stage, "status": o.status, "previous": o.previous, "seconds": round(o.seconds, 3),
                        "reason": o.reason, "stats": o.stats} for o in result.outcomes],
            "rejected": None if rejected is None else {"stage": rejected.stage, "reason": rejected.reason},
            "not_available": list(result.not_available),
            "report": str(result.scene.report_index_path) if result.scene.report_index_path.is_file() else None}


def status_document(scene: SceneDir) -> dict:
    """status --json: what status prints, as data."""
    from .scene_report.facts import stage_rows

    meta = scene.read_meta()
    stages = [{"stage": r.name, "status": r.status, "seconds": r.seconds, "reason": r.reason or None,
               "stats": r.stats} for r in stage_rows(scene)]
    return {"scene": str(scene.root), "name": meta["name"], "category": meta["category"],
            "source": meta["source"].get("path"), "stages": stages,
            "report": str(scene.report_index_path) if scene.report_index_path.is_file() else None}


def status_lines(scene: SceneDir) -> list[str]:
    meta = scene.read_meta()
    state = SceneState.load(scene)
    lines = [f"scene {meta['name']} ({meta['category']}) from {meta['source']['path']}"]
    from .stages import PLANNED_STAGES, STAGES

    have = {s.name for s in STAGES}
    for name in PLANNED_STAGES:
        entry = state.get(name)
        if name not in have:
            lines.append(f"  {name:<10} not available in this version")
        elif entry is None:
            lines.append(f"  {name:<10} not run")
        else:
            secs = f" in {entry['seconds']:.1f} s" if "seconds" in entry else ""
            lines.append(f"  {name:<10} {entry['status']}{secs}: {_stats_text(entry.get('stats', {}))}")
            if entry.get("reason"):
                lines.append(f"  {'':<10} reason: {entry['reason']}")
    return lines


def load_ground_truth(path: Path, scene: SceneDir) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Ground-truth poses (JSON: frames with name or time_s, R and t of cam_from_world) by image name."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        entries = data["frames"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise InputError(f"not a ground-truth pose file ({exc})", path=path) from None
    index = json.loads(scene.frames_index_path.read_text(encoding="utf-8"))
    by_time = {round(r["time_s"], 3): r["name"] for r in index["kept"] if "time_s" in r}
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


def ground_truth_summary(scene: SceneDir, gt_path: Path) -> dict | None:
    """The poses of the published (else gated) model against a ground-truth file, aligned;
    None without a model, {"error": ...} when they cannot be compared."""
    from .io import colmap

    model_dir = scene.sparse_dir if scene.sparse_dir.is_dir() else scene.gated_model_dir
    if not model_dir.is_dir():
        return None
    est = colmap.world_from_cam_poses(colmap.read_model(model_dir))
    true = load_ground_truth(gt_path, scene)
    try:
        return compare_poses(est, true).summary()
    except ValueError as exc:
        return {"error": str(exc)}


def ground_truth_lines(scene: SceneDir, gt_path: Path) -> list[str]:
    from .io import colmap

    s = ground_truth_summary(scene, gt_path)
    if s is None:
        return []
    if "error" in s:
        return [f"ground truth: cannot compare ({s['error']})"]
    lines = [
        f"ground truth: {s['images']} images compared after a similarity alignment",
        f"  rotation error: median {s['rotation_median_deg']:.3f} deg, max {s['rotation_max_deg']:.3f} deg",
        f"  camera position error: median {100 * s['position_median_rel']:.2f} %, "
        f"max {100 * s['position_max_rel']:.2f} % of the trajectory radius",
        f"  relative rotation error (all pairs): median {s['relative_rotation_median_deg']:.3f} deg",
    ]
    true_camera = json.loads(Path(gt_path).read_text(encoding="utf-8")).get("camera")
    if true_camera and scene.gated_model_dir.is_dir():
        cameras = colmap.camera_summaries(colmap.read_model(scene.gated_model_dir))
        if len(cameras) == 1:
            est = cameras[0]
            lines.append(f"  focal length: {est['params'][0]:.1f} px recovered, {true_camera['params'][0]:.1f} px "
                         f"true ({est['model']} {', '.join(f'{p:.4g}' for p in est['params'])})")
    return lines
