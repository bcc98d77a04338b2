"""crosscheck: the published frames reconstructed a second time with the other feature backend,
and where the two references disagree.

A reference pose is only as good as the pipeline that made it; two independent pipelines that
agree are evidence that neither is off, and a pair where they disagree beyond both models'
own error bars is a pair whose reference should not be trusted (Brachmann et al., ICCV 2021,
on how the reference pipeline can change a ranking).

The second reconstruction runs on the published images (undistorted, anonymised) as an image
folder, with the built-in preset of the other backend: SIFT as for statues when the scene was
built with ALIKED + LightGlue, ALIKED + LightGlue as for vegetation otherwise; its own camera
(RADIAL, estimated), the scene's camera mode, and the frames, sfm and gate stages. It lives in
`crosscheck/` of the scene (a scene folder of its own, resumed when run again). The two models
are compared by what D2P scores and no gauge affects: per pair the angle between the relative
rotations and between the relative translation directions; per image, after a similarity
alignment of the camera centres, the rotation and position differences.

A pair is flagged when a difference exceeds 3 sigma of the difference (the two models' sigmas
added in quadrature; the published one from pairs.json, the second from its own covariance),
and is at least FLAG_FLOOR_DEG: below that, two good references differ by their features'
noise alone and a flag would say nothing.

Two pipelines that share an assumption cannot reveal it: on fountain-P11 SIFT and ALIKED +
LightGlue agreed to 0.037 deg while both were 0.23 deg from the calibration, the principal point
held at the centre by both. So the published model is also re-adjusted under what it assumed
(ASSUMPTIONS: the principal point the other way round from the gate's decision, and a radial
distortion left in the undistorted images), and each variant's move of the published pairs is
reported beside the agreement: a sensitivity, not a verdict (a variant the data do not
constrain moves the poses too).

Reads: the published images, sparse model and pairs.json. Writes: crosscheck_dir (the second
scene), crosscheck_path (report/crosscheck.json).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from . import protocol
from .backends import features
from .categories import CATEGORY_DEFAULTS
from .compare import compare_poses, relative_pose_errors
from .errors import InputError
from .ingest import ingest, write_report
from .io import colmap
from .io.fsutil import atomic_write_json, check_replaceable_dir, exclusive_lock, mark_owned
from .log import get_logger
from .manifest import SceneSpec
from .scene import SceneDir, read_json_file

log = get_logger(__name__)

FLAG_SIGMAS = 3.0
FLAG_FLOOR_DEG = 0.5
OWNER = "d2p-data crosscheck (the second reconstruction of this scene)"


@dataclass(frozen=True)
class CrosscheckResult:
    scene: SceneDir
    record: dict

    @property
    def flagged(self) -> list[dict]:
        return [p for p in self.record["pairs"] if p["flagged"]]


def other_backend(sfm_options: dict) -> str:
    """The backend a crosscheck reconstructs with by default: the published one's partner."""
    return features.get(sfm_options.get("feature_backend", "sift")).crosscheck_partner


def preset_for(backend: str, fallback: str) -> str:
    """The built-in category whose preset uses `backend` (statues: SIFT, vegetation: ALIKED +
    LightGlue); for a backend no preset uses, `fallback` (the scene's own category)."""
    return next(
        (name for name, preset in CATEGORY_DEFAULTS.items() if preset.get("sfm", {}).get("feature_backend") == backend),
        fallback,
    )


def flag(difference_deg: float, sigma_deg: float) -> bool:
    return difference_deg > max(FLAG_SIGMAS * sigma_deg, FLAG_FLOOR_DEG)


def assumptions(meta: dict) -> list[tuple[str, dict]]:
    """(what the variant assumes, assumption_variant's arguments) for this scene."""
    refined = ((meta.get("gate") or {}).get("principal_point") or {}).get("refined", False)
    point = (
        ("principal point held at the image centre", {"principal_point": "centre"})
        if refined
        else ("principal point free", {"principal_point": "free"})
    )
    return [point, ("radial distortion left in the images (RADIAL refined)", {"camera_model": "RADIAL"})]


def sensitivity(published, pairs: list[tuple[str, str]], meta: dict) -> list[dict]:
    """Per assumption: how far the published pairs move when the model is re-adjusted under it."""
    ref = colmap.world_from_cam_poses(published)
    rows = []
    for label, change in assumptions(meta):
        variant = colmap.assumption_variant(published, **change)
        rot, trans = relative_pose_errors(colmap.world_from_cam_poses(variant), ref, pairs)
        rows.append(
            {
                "assumption": label,
                "pairs": len(pairs),
                "median_rotation_diff_deg": round(float(np.median(rot)), 6) if len(rot) else None,
                "max_rotation_diff_deg": round(float(np.max(rot)), 6) if len(rot) else None,
                "median_translation_diff_deg": round(float(np.median(trans)), 6) if len(trans) else None,
                "max_translation_diff_deg": round(float(np.max(trans)), 6) if len(trans) else None,
                "mean_error_px": round(protocol.reprojection_check(colmap.reprojection_errors(variant)).mean, 4),
            }
        )
    return rows


def run_crosscheck(scene: SceneDir, *, num_threads: int = -1, backend: str | None = None) -> CrosscheckResult:
    """Reconstruct the published images again (with `backend`, default the published backend's
    partner) and compare; the record goes to report/crosscheck.json."""

    if (
        not scene.exists()
        or not scene.sparse_dir.is_dir()
        or not scene.images_dir.is_dir()
        or not scene.pairs_json_path.is_file()
    ):
        raise InputError(
            "not a published scene (no images/, sparse/ and pairs.json)",
            path=scene.root,
            hint="run 'd2p-data ingest' on its source first, through the pairs stage",
        )
    meta = scene.read_meta()
    sfm = (meta.get("options") or {}).get("sfm") or {}
    if backend is None:
        backend = other_backend(sfm)
    features.get(backend)  # an unknown name is an input error before anything is written
    category = preset_for(backend, meta.get("category", "statues"))
    second = SceneDir(scene.crosscheck_dir)
    with exclusive_lock(scene.lock_path, f"scene {scene.name}"):
        published = colmap.read_model(scene.sparse_dir)
        pairs_record = read_json_file(scene.pairs_json_path, "pairs.json")
        check_replaceable_dir(second.root, "crosscheck folder")
        if not second.root.exists():
            second.root.mkdir(parents=True)
            mark_owned(second.root, OWNER)
        largest = max(max(c["width"], c["height"]) for c in colmap.camera_summaries(published))
        overrides = {
            "frames": {"max_size": largest, "blur_threshold": 0.0},
            "sfm": {
                "camera_mode": sfm.get("camera_mode", "single"),
                "num_threads": num_threads,
                "feature_backend": backend,
            },
        }
        spec = SceneSpec(
            name=scene.name,
            category=category,
            source=scene.images_dir,
            anonymise=False,
            licence="(crosscheck)",
            device="(crosscheck)",
        )
        log.info("crosscheck: %s reconstructed again with %s (the %s preset)", scene.name, backend, category)
        result = ingest(spec, second.root, overrides=overrides, until="gate", scene_root=second.root)
        last = result.outcomes[-1]
        status = last.previous if last.status == "skipped" else last.status  # resumed: as it ended before
        record = compare(scene, published, pairs_record, second, backend, last.stage, status, last.reason)
        published_pairs = [(r["image1"], r["image2"]) for r in pairs_record.get("pairs", [])]
        record["assumptions"] = sensitivity(published, published_pairs, meta)
        atomic_write_json(scene.crosscheck_path, record)

    write_report(scene)  # with its Crosscheck section
    return CrosscheckResult(scene, record)


def _second_names(second: SceneDir) -> dict[str, str]:
    """The second scene's frame name -> the published image it was made from."""
    index = json.loads(second.frames_index_path.read_text(encoding="utf-8"))
    return {r["name"]: r["source_name"] for r in index.get("kept", [])}


def compare(
    scene: SceneDir,
    published,
    pairs_record: dict,
    second: SceneDir,
    backend: str,
    stage: str,
    status: str,
    reason: str | None,
) -> dict:
    pairs = [(r["image1"], r["image2"]) for r in pairs_record.get("pairs", [])]
    sigma = {
        (r["image1"], r["image2"]): (r.get("rotation_sigma_deg"), r.get("translation_sigma_deg"))
        for r in pairs_record.get("pairs", [])
    }
    ref = colmap.world_from_cam_poses(published)
    record = {
        "scene": scene.name,
        "second_backend": backend,
        "second_stopped_at": stage,
        "second_status": status,
        "second_reason": reason,
        "rule": f"flagged when a difference exceeds {FLAG_SIGMAS:g} sigma of the difference and {FLAG_FLOOR_DEG:g} deg",
        "images": [],
        "pairs": [],
        "summary": {},
    }
    if stage != "gate" or status != "done" or not second.gated_model_dir.is_dir():
        record["summary"] = {"pairs": len(pairs), "pairs_checked": 0, "pairs_flagged": 0}
        return record
    model = colmap.read_model(second.gated_model_dir)
    names = _second_names(second)
    other = {names.get(n, n): pose for n, pose in colmap.world_from_cam_poses(model).items()}
    both = [p for p in pairs if p[0] in other and p[1] in other]
    common = set(ref) & set(other)
    if len(common) >= 3:
        comparison = compare_poses(other, ref)
        record["images"] = [
            {"name": n, "rotation_diff_deg": round(float(r), 6), "position_diff_rel": round(float(d), 6)}
            for n, r, d in zip(comparison.names, comparison.rotation_error_deg, comparison.position_error)
        ]
    second_sigmas = {}
    if both:
        inverse = {v: k for k, v in names.items()}
        computed = colmap.relative_pose_sigmas(model, [(inverse.get(a, a), inverse.get(b, b)) for a, b in both])
        second_sigmas = {(names.get(a, a), names.get(b, b)): s for (a, b), s in computed.pairs.items()}
    rot, trans = relative_pose_errors(other, ref, both)
    for (a, b), dr, dt in zip(both, rot, trans):
        s2 = second_sigmas[(a, b)]
        s_rot = float(np.hypot(sigma[(a, b)][0] or 0.0, s2.rotation_deg))
        s_trans = float(np.hypot(sigma[(a, b)][1] or 0.0, s2.translation_deg))
        record["pairs"].append(
            {
                "image1": a,
                "image2": b,
                "rotation_diff_deg": round(float(dr), 6),
                "translation_diff_deg": round(float(dt), 6),
                "rotation_sigma_deg": round(s_rot, 6),
                "translation_sigma_deg": round(s_trans, 6),
                "flagged": bool(flag(dr, s_rot) or flag(dt, s_trans)),
            }
        )
    rows = record["pairs"]
    record["summary"] = {
        "pairs": len(pairs),
        "pairs_checked": len(rows),
        "pairs_flagged": sum(r["flagged"] for r in rows),
        "images": len(ref),
        "images_registered_by_both": len(common),
        "median_rotation_diff_deg": _median(rows, "rotation_diff_deg"),
        "max_rotation_diff_deg": _max(rows, "rotation_diff_deg"),
        "median_translation_diff_deg": _median(rows, "translation_diff_deg"),
        "max_translation_diff_deg": _max(rows, "translation_diff_deg"),
        "second_mean_error_px": round(protocol.reprojection_check(colmap.reprojection_errors(model)).mean, 4),
    }
    return record


def _median(rows: list[dict], key: str) -> float | None:
    return round(float(np.median([r[key] for r in rows])), 6) if rows else None


def _max(rows: list[dict], key: str) -> float | None:
    return round(float(np.max([r[key] for r in rows])), 6) if rows else None
