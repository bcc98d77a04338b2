"""What the d2p-data commands print: lines of text or JSON documents made of the library's data
(the library returns data; only the CLI prints)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import typer

from ..ground_truth import ground_truth_summary
from ..io import colmap
from ..io.model_files import has_binary_model
from ..readable import stats_text
from ..scene import SceneDir
from ..scene_report.facts import stage_rows
from .common import error_handler, exit_codes

log = logging.getLogger("d2p_data.cli")

# A command that runs stages can end in any of these.
EXIT_CODES = exit_codes(0, 1, 2, 3, 4)
handle_errors = error_handler(log, "interrupted; rerun the same command to resume")


def print_outcomes(result) -> None:
    for line in outcome_lines(result):
        typer.echo(line)


def exit_for(result) -> None:
    """Exit code 4, with the stage and the reason, when a rule rejected the scene."""
    rejected = result.rejected
    if rejected is not None:
        typer.echo(f"error: scene rejected at {rejected.stage}: {rejected.reason}", err=True)
        raise typer.Exit(4)


def _stats_text(stats: dict) -> str:
    return stats_text(stats)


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
    return {
        "scene": str(result.scene.root),
        "stages": [
            {
                "stage": o.stage,
                "status": o.status,
                "previous": o.previous,
                "seconds": round(o.seconds, 3),
                "reason": o.reason,
                "stats": o.stats,
            }
            for o in result.outcomes
        ],
        "rejected": None if rejected is None else {"stage": rejected.stage, "reason": rejected.reason},
        "report": str(result.scene.report_index_path) if result.scene.report_index_path.is_file() else None,
    }


def status_document(scene: SceneDir) -> dict:
    """status --json: what status prints, as data."""

    meta = scene.read_meta()
    stages = [
        {"stage": r.name, "status": r.status, "seconds": r.seconds, "reason": r.reason or None, "stats": r.stats}
        for r in stage_rows(scene)
    ]
    return {
        "scene": str(scene.root),
        "name": meta["name"],
        "category": meta["category"],
        "source": meta["source"].get("path"),
        "stages": stages,
        "report": str(scene.report_index_path) if scene.report_index_path.is_file() else None,
    }


def status_lines(scene: SceneDir) -> list[str]:
    """status: the rows status --json gives (scene_report.facts.stage_rows), as text."""

    meta = scene.read_meta()
    lines = [f"scene {meta['name']} ({meta['category']}) from {meta['source']['path']}"]
    for row in stage_rows(scene):
        if row.status == "not run":
            lines.append(f"  {row.name:<10} not run")
            continue
        secs = f" in {row.seconds:.1f} s" if row.seconds is not None else ""
        lines.append(f"  {row.name:<10} {row.status}{secs}: {_stats_text(row.stats)}")
        if row.reason:
            lines.append(f"  {'':<10} reason: {row.reason}")
    return lines


def ground_truth_lines(scene: SceneDir, gt_path: Path) -> list[str]:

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
    # the distorted camera: the gate's model, or sfm's where the gate rejected the scene
    distorted = next(
        (d for d in (scene.gated_model_dir, scene.sfm_model_dir) if d.is_dir() and has_binary_model(d)), None
    )
    if true_camera and distorted is not None:
        cameras = colmap.camera_summaries(colmap.read_model(distorted))
        if len(cameras) == 1:
            est = cameras[0]
            lines.append(
                f"  focal length: {est['params'][0]:.1f} px recovered, {true_camera['params'][0]:.1f} px "
                f"true ({est['model']} {', '.join(f'{p:.4g}' for p in est['params'])})"
            )
    return lines
