"""What a scene's report shows, gathered from the scene's own files: data only, no HTML, no plots.

Every figure the page shows comes from here, so the tests check the data behind each plot
without a browser, and the browser tests compare the page with scene.json through it.
A scene may be partial (rejected at sfm, failed, or unpacked from a tarball, which holds no
frames and no COLMAP workspace): every part is None when its files are absent.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import protocol
from ..compare import compare_poses
from ..errors import InputError
from ..ground_truth import load_ground_truth
from ..io import colmap
from ..io.frames_index import read_frames_index
from ..log import get_logger
from ..pose_uncertainty import dominant_term_counts, uncertainty_summary
from ..scene import SceneDir
from ..stages import STAGE_NAMES
from ..state import SceneState

log = get_logger(__name__)

# A frame's status in the strip, in pipeline order.
KEPT, BLURRED, UNREGISTERED, REMOVED, PUBLISHED = (
    "sampled",
    "dropped: blurred",
    "not registered",
    "removed by the gate",
    "published",
)


@dataclass(frozen=True)
class FrameRow:
    name: str
    status: str  # one of the statuses above
    reason: str = ""  # why it was dropped, not registered or removed
    time_s: float | None = None
    sharpness: float | None = None  # relative to its window's median (frames.json sharpness_rel)
    image_error: float | None = None  # mean reprojection error (px) in the gated model


@dataclass(frozen=True)
class StageRow:
    name: str
    status: str  # done | rejected | failed | running | not run
    seconds: float | None
    reason: str
    stats: dict[str, Any]


@dataclass
class ModelFacts:
    """One COLMAP model: the published one (sparse/) when there is one, else the gated or the
    SfM model, so a rejected scene is still seen."""

    label: str  # which model this is, in words
    names: list[str]  # registered images, sorted
    centres: np.ndarray  # (N, 3) camera centres
    rotations: np.ndarray  # (N, 3, 3) world_from_cam
    points: np.ndarray  # (P, 3)
    track_lengths: np.ndarray  # (P,)
    triangulation_deg: np.ndarray  # (P,) widest angle between two rays of each point
    observation_errors: np.ndarray  # (O,) reprojection error of every observation (px)
    image_errors: dict[str, float]  # name -> mean observation error (px)
    covisibility: np.ndarray  # (N, N) 3D points two images share


@dataclass
class SceneFacts:
    name: str
    category: str
    root: Path
    meta: dict[str, Any]
    verdict: str  # "published", "rejected at <stage>", "failed at <stage>", "incomplete: ..."
    verdict_reason: str  # the stage's reason, in its words
    verdict_class: str  # ok | rejected | failed | incomplete
    stages: list[StageRow]
    summary: dict[str, Any]  # figure key -> value, in the order shown; keys name scene.json fields
    frames: list[FrameRow]
    model: ModelFacts | None
    cameras: list[dict]  # the distorted cameras (the gate's report), with their checks
    published_cameras: list[dict]  # the PINHOLE cameras of sparse/
    anonymisation: dict[str, Any] | None
    pairs: dict[str, Any] | None
    ground_truth: dict[str, Any] | None
    notes: list[str] = field(default_factory=list)  # what could not be read, in words
    crosscheck: dict[str, Any] | None = None  # report/crosscheck.json (d2p-data crosscheck)


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def stage_rows(scene: SceneDir) -> list[StageRow]:
    """Each stage's status, time, reason and stats: the one source of `status`, `status --json`
    and the report. A scene folder's state.json says what is current (a stage it does not list
    has not run since something upstream changed); an unpacked package has no state.json, and
    the stats its scene.json publishes tell."""

    state = SceneState.load(scene)
    stats = {} if scene.state_path.is_file() else dict(scene.read_meta().get("stats", {}))
    if not scene.state_path.is_file() and protocol.PublishedLayout(scene.root).manifest_path.is_file():
        # a package cannot publish its own stats (their sha256 is the package's): the folder is it
        stats.setdefault("package", {"status": "done", "packaged": True})
    rows = []
    for name in STAGE_NAMES:
        entry = state.get(name) or {}
        recorded = stats.get(name, {})
        status = entry.get("status") or recorded.get("status") or "not run"
        shown = entry.get("stats") or {k: v for k, v in recorded.items() if k not in ("status", "reason")}
        rows.append(
            StageRow(name, status, entry.get("seconds"), entry.get("reason") or recorded.get("reason") or "", shown)
        )
    return rows


def verdict(rows: list[StageRow]) -> tuple[str, str, str]:
    """(verdict in a few words, its reason, its class: ok | rejected | failed | incomplete)."""
    for row in rows:
        if row.status in ("rejected", "failed"):
            return f"{row.status} at {row.name}", row.reason, row.status
        if row.status != "done":
            return f"incomplete: {row.name} {row.status}", "", "incomplete"
    return "published", "every stage done", "ok"


def frame_rows(scene: SceneDir) -> list[FrameRow]:
    """Every sampled frame with what became of it."""
    index = {}
    if scene.frames_index_path.is_file():
        try:
            index = read_frames_index(scene.frames_index_path)
        except InputError as exc:  # a report shows a broken scene too
            log.warning("report: %s", exc.one_line())
    sfm = _json(scene.sfm_summary_path) or {}
    gate = _json(scene.gate_report_path) or {}
    removed = {r["name"]: r for r in gate.get("removed", [])}
    unregistered = sfm.get("unregistered") or {}
    per_image = gate.get("per_image_error") or {}
    published = {p.name for p in scene.images_dir.iterdir()} if scene.images_dir.is_dir() else set()
    rows = []
    for record in index.get("kept", []):
        name = record["name"]
        common = {"time_s": record.get("time_s"), "sharpness": record.get("sharpness_rel")}
        if name in removed:
            r = removed[name]
            rows.append(FrameRow(name, REMOVED, f"{r.get('reason', '')} ({r.get('image_error', '?')} px)", **common))
        elif name in unregistered:
            rows.append(FrameRow(name, UNREGISTERED, str(unregistered[name]), **common))
        elif name in published:
            rows.append(FrameRow(name, PUBLISHED, "", image_error=per_image.get(name), **common))
        else:
            rows.append(FrameRow(name, KEPT, "", image_error=per_image.get(name), **common))
    for record in index.get("dropped_blurred", []):
        rows.append(
            FrameRow(
                record["name"],
                BLURRED,
                f"sharpness {record.get('sharpness_rel', 0):.2f} x its window's median",
                record.get("time_s"),
                record.get("sharpness_rel"),
            )
        )
    if not index:  # a packaged scene: its published images are all there is
        rows = [FrameRow(n, PUBLISHED, "") for n in sorted(published)]
    return sorted(rows, key=lambda r: (r.time_s if r.time_s is not None else 0.0, r.name))


def model_facts(scene: SceneDir) -> ModelFacts | None:

    for label, path in (
        ("published model (sparse/, undistorted)", scene.sparse_dir),
        ("gated model (gated/)", scene.gated_model_dir),
        ("SfM model before the gate (colmap/model)", scene.sfm_model_dir),
    ):
        # a rejected scene keeps its model folders, empty
        if path.is_dir() and any((path / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            try:
                recon = colmap.read_model(path)
            except Exception as exc:  # noqa: BLE001  (an unreadable model: the next one is shown)
                log.warning("report: %s cannot be read (%s)", path, exc)
                continue
            break
    else:
        return None
    poses = colmap.world_from_cam_poses(recon)
    names = sorted(poses)
    xyz, tracks, _ = colmap.point_cloud(recon)
    errors = colmap.reprojection_errors(recon)
    observed = colmap.image_points(recon)
    ids = [set(observed[n].ids.tolist()) for n in names]
    covis = np.zeros((len(names), len(names)), np.int64)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            covis[i, j] = covis[j, i] = len(ids[i] & ids[j])
        covis[i, i] = len(ids[i])
    return ModelFacts(
        label,
        names,
        np.array([poses[n][1] for n in names]).reshape(-1, 3),
        np.array([poses[n][0] for n in names]).reshape(-1, 3, 3),
        xyz,
        tracks,
        colmap.triangulation_angles(recon),
        np.concatenate([errors[n] for n in names]) if names else np.zeros(0),
        {n: float(np.mean(errors[n])) if len(errors[n]) else 0.0 for n in names},
        covis,
    )


def distortion_curve(camera: dict, samples: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """How far a camera record's lens moves a point (px), by undistorted radius (px) from the
    principal point out to the farthest corner (colmap.radial_displacement)."""

    return colmap.radial_displacement(camera, samples)


def summary(meta: dict, rows: list[StageRow], frames: list[FrameRow]) -> dict[str, Any]:
    """The headline figures, keyed by where they live in scene.json (the browser test compares)."""
    stats = meta.get("stats", {})
    source = meta.get("source", {})
    gate = stats.get("gate", {})
    point = (meta.get("gate") or {}).get("principal_point") or {}  # issue 46: said where a user reads
    sfm = stats.get("sfm", {})
    frames_stats = stats.get("frames", {})
    out: dict[str, Any] = {
        "category": meta.get("category"),
        "source.name": Path(str(source.get("path", ""))).name or source.get("name"),
        "source.duration_s": source.get("duration_s"),
        "source.size": "x".join(str(v) for v in source["size"]) if source.get("size") else None,
        "source.rotation": source.get("rotation"),
        "source.colour": colour_text(source.get("colour")),
        "source.published_colour": published_text(source.get("colour")),
        "stats.frames.decoded": frames_stats.get("decoded"),
        "stats.frames.kept": frames_stats.get("kept"),
        "stats.frames.dropped_blurred": frames_stats.get("dropped_blurred"),
        "stats.sfm.registered": sfm.get("registered"),
        "stats.sfm.total": sfm.get("total"),
        "stats.sfm.mappers": sfm.get("mappers"),
        "stats.gate.error_before": gate.get("error_before"),
        "stats.gate.error_after": gate.get("error_after"),
        "stats.gate.images_removed": gate.get("images_removed"),
        "gate.principal_point.reason": point.get("reason"),
        "gate.principal_point.weakly_determined": point.get("weakly_determined"),
        "stats.pairs.pairs": stats.get("pairs", {}).get("pairs"),
        "stats.package.sha256": stats.get("package", {}).get("sha256"),
        "anonymisation.applied": meta.get("anonymisation", {}).get("applied"),
    }
    if not frames_stats and frames:
        out["images"] = len(frames)
    return {k: v for k, v in out.items() if v is not None}


_TRANSFER_NAMES = {"arib-std-b67": "HLG", "smpte2084": "PQ"}


def colour_text(colour) -> str | None:
    """`HDR HLG: arib-std-b67, bt2020, bt2020nc, tv` (transfer, primaries, matrix, range as the
    stream declares them)."""
    if not isinstance(colour, dict):
        return None
    kind = f"HDR {_TRANSFER_NAMES.get(colour.get('transfer'), '')}".strip() if colour.get("hdr") else "SDR"
    return f"{kind}: " + ", ".join(str(colour.get(k)) for k in ("transfer", "primaries", "matrix", "range"))


def published_text(colour) -> str | None:
    """What the published frames are, in a few words (frames.json holds the whole conversion)."""
    if not isinstance(colour, dict):
        return None
    if colour.get("hdr"):
        return "SDR BT.709, tone-mapped (BT.2100, BT.2408 reference white, Mobius roll-off)"
    return f"as decoded ({colour.get('matrix_used')} matrix)"


def anonymisation_facts(scene: SceneDir) -> dict[str, Any] | None:
    report = _json(scene.anonymise_report_path)
    if not report:
        return None
    images = report.get("images", [])
    return {
        "masked_fraction": {e["image"]: e["masked_fraction"] for e in images},
        "kept": report.get("kept_for_review", []),
        "regions": sum(len(e.get("regions", [])) for e in images),
        "models": report.get("models", []),
        "contact_sheet": scene.contact_sheet_path.is_file(),
    }


def pairs_facts(scene: SceneDir) -> dict[str, Any] | None:
    data = _json(scene.pairs_json_path)
    if not data:
        if not scene.pairs_path.is_file():
            return None
        lines = [ln.split() for ln in scene.pairs_path.read_text(encoding="utf-8").splitlines() if ln.strip()]
        return {"pairs": [(a, b) for a, b, *_ in lines], "overlaps": [], "valid_pairs": None, "options": {}}
    rows = data.get("pairs", [])
    with_sigmas = all(isinstance(p.get(f), (int, float)) for p in rows for f in protocol.PAIR_SIGMA_FIELDS)
    return {
        "pairs": [(p["image1"], p["image2"]) for p in rows],
        "overlaps": [p["overlap"] for p in rows],
        "rotation_sigma": [p["rotation_sigma_deg"] for p in rows] if rows and with_sigmas else [],
        "translation_sigma": [p["translation_sigma_deg"] for p in rows] if rows and with_sigmas else [],
        "uncertainty": uncertainty_summary(rows) if rows and with_sigmas else None,
        "dominant_terms": dominant_term_counts(rows) if rows and with_sigmas else None,
        "valid_pairs": data.get("valid_pairs"),
        "options": data.get("options", {}),
    }


def ground_truth_facts(scene: SceneDir, model: ModelFacts | None, meta: dict) -> dict[str, Any] | None:

    path = meta.get("ground_truth")
    if not path or model is None or not Path(path).is_file() or not scene.frames_index_path.is_file():
        return None
    try:
        true = load_ground_truth(Path(path), scene)
        est = {n: (R, c) for n, R, c in zip(model.names, model.rotations, model.centres)}
        comparison = compare_poses(est, true)
    except Exception as exc:  # noqa: BLE001  (a ground truth that does not fit is a note)
        return {"error": str(exc)}
    return {
        "names": list(comparison.names),
        "rotation_deg": comparison.rotation_error_deg.tolist(),
        "position_rel": comparison.position_error.tolist(),
        "summary": comparison.summary(),
        "file": str(path),
    }


def gather(scene: SceneDir) -> SceneFacts:
    meta = scene.read_meta()
    rows = stage_rows(scene)
    text, reason, css = verdict(rows)
    frames = frame_rows(scene)
    notes = []
    try:
        model = model_facts(scene)
    except Exception as exc:  # noqa: BLE001
        model, notes = None, [f"the model could not be read: {exc}"]
    gate = _json(scene.gate_report_path) or {}
    cameras = [dict(c) for c in gate.get("cameras", [])]
    return SceneFacts(
        name=meta.get("name", scene.name),
        category=meta.get("category", ""),
        root=scene.root,
        meta=meta,
        verdict=text,
        verdict_reason=reason,
        verdict_class=css,
        stages=rows,
        summary=summary(meta, rows, frames),
        frames=frames,
        model=model,
        cameras=cameras,
        published_cameras=meta.get("cameras", []),
        anonymisation=anonymisation_facts(scene),
        pairs=pairs_facts(scene),
        ground_truth=ground_truth_facts(scene, model, meta),
        notes=notes,
        crosscheck=_json(scene.crosscheck_path),
    )
