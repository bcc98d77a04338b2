"""gate: the pose reference must have a mean reprojection error below 1 px, with plausible cameras.

Reads: sfm_model_dir, sfm_summary_path, frames_index_path. Writes: gated_model_dir, gate_report_path.

The error is the published model's, measured as the protocol says (d2p_data/protocol.py,
ReprojectionCheck: in the undistorted PINHOLE cameras the undistort stage will make of this
model), and the limit is at most the protocol's, so a scene that passes the gate passes
validate's error check after undistortion.

A camera that fails d2p_data/cameras.py's rule (a distortion that folds over inside the
image, or an undistorted image far from the original's size) is refit first with the next
simpler model (RADIAL -> SIMPLE_RADIAL) and the model re-adjusted; when the simplest model
with distortion fails too, or sfm held the intrinsics fixed, the scene is rejected instead.

While the model fails, one step at a time: images flagged soft by the frames stage are
removed first, then the image with the highest mean error while it is above
max_image_error; each removal is followed by a bundle adjustment. When no image stands out,
observations above max_observation_error are filtered (COLMAP's mapper rule) and images
that lose more than half of their observations go with them; if the model still fails, the
worst image is removed. Every step records what it removed and the error before and after.
The scene is rejected rather than lose more than max_removed_fraction of its images.

A model that passes also records how well it knows its relative poses (`pose_uncertainty`:
the bundle adjustment's covariance over every valid pair, io/colmap/covariance.py): the
share of pairs whose translation direction is less certain than 1 deg. The error gate
cannot see this (a pair of frames a few centimetres apart has a tiny reprojection error and
an almost arbitrary translation direction); it is recorded, and the pairs stage can drop
such pairs (pairs.max_translation_sigma_deg).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import cameras, protocol
from ..io import colmap
from ..io.frames_index import relative_sharpness
from ..io.fsutil import atomic_dir, atomic_write_json
from ..log import get_logger
from ..options import check_bounds
from ..pose_uncertainty import uncertainty_summary
from ..scene import SceneDir
from .base import StageResult
from .sfm import intrinsics_fixed

log = get_logger(__name__)
VERSION = 4


@dataclass(frozen=True, kw_only=True)
class GateOptions:
    max_mean_error: float = protocol.MAX_MEAN_REPROJECTION_ERROR_PX
    """The model passes when its mean reprojection error (px, over all observations) is below this (at most the protocol's 1 px)."""
    max_image_error: float = 2.0
    """An image whose own mean error (px) exceeds this is removed, worst first."""
    soft_sharpness: float = 0.7
    """Images whose sharpness is below this fraction of the scene median are removed first when the model fails."""
    min_image_observations: int = 30
    """Remove an image with fewer observations (3D points seen) than this: its pose is too weakly
    supported to be a reference, whatever its error (COLMAP registers an image with 30 inliers)."""
    max_observation_error: float = 4.0
    """When no image stands out, observations with a larger error (px) are filtered, as COLMAP's mapper does."""
    max_removed_fraction: float = 0.2
    """Reject the scene rather than remove more than this fraction of its registered images."""
    max_steps: int = 30
    """Most removal steps before the scene is rejected."""
    refine_focal: bool = True
    """Refine the focal length in the gate's bundle adjustment (never when sfm held the intrinsics fixed)."""
    refine_distortion: bool = True
    """Refine the distortion parameters in the gate's bundle adjustment (never when sfm held the intrinsics fixed)."""

    def __post_init__(self) -> None:
        protocol.check_error_limit(self.max_mean_error, "max_mean_error")
        check_bounds(self, {"soft_sharpness": (0, 1), "min_image_observations": (0, 1 << 20),
                            "max_steps": (1, 10_000), "max_image_error": (0, 1e4), "max_observation_error": (0, 1e4)})
        if self.max_image_error <= 0 or self.max_observation_error <= 0:
            raise ValueError("error thresholds must be > 0")
        if not 0 <= self.max_removed_fraction < 1:
            raise ValueError("max_removed_fraction must be in [0, 1)")


@dataclass(frozen=True)
class ErrorStats:
    mean: float
    images: int
    observations: int
    per_image: dict[str, float]
    per_image_observations: dict[str, int]

    def as_dict(self) -> dict:
        return {"mean_error": round(self.mean, 4), "images": self.images, "observations": self.observations}


def error_stats(recon) -> ErrorStats:
    """The published (undistorted) model's errors; see the module docstring."""
    errors = colmap.reprojection_errors(recon, undistorted=True)
    check = protocol.reprojection_check(errors)
    per_image = {name: float(e.mean()) if e.size else 0.0 for name, e in errors.items()}
    return ErrorStats(check.mean, len(errors), check.observations, per_image,
                      {n: int(e.size) for n, e in errors.items()})


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.gated_model_dir, scene.gate_report_path]


def frame_sharpness(scene: SceneDir) -> dict[str, float]:
    """Sharpness of every kept frame relative to the scene median, as the frames stage measured it."""
    return relative_sharpness(scene.frames_index_path)


def weak_images(stats: ErrorStats, opts: GateOptions) -> list[str]:
    return sorted(n for n, c in stats.per_image_observations.items() if c < opts.min_image_observations)


def choose_removal(stats: ErrorStats, soft: dict[str, float], opts: GateOptions) -> tuple[list[str], str]:
    """What to remove next: soft frames first, then the worst image above max_image_error.
    An empty list means no image is bad on its own: the next step filters observations."""
    soft_registered = sorted(n for n in soft if n in stats.per_image)
    if soft_registered:
        return soft_registered, "blurred"
    name, err = max(stats.per_image.items(), key=lambda kv: kv[1])
    if err > opts.max_image_error:
        return [name], "high_error"
    return [], ""


def _observation_counts(recon) -> dict[str, int]:
    return {name: int(e.size) for name, e in colmap.reprojection_errors(recon).items()}


def _refit_cameras(recon, failing: list[cameras.CameraCheck]) -> list[dict]:
    """Each failing camera gets the next simpler model; returns what changed."""
    changes = []
    for check in failing:
        simpler = cameras.SIMPLER.get(check.model)
        if simpler is None:  # cannot happen for a model with distortion; no-distortion models pass
            continue
        colmap.simplify_camera(recon, check.camera_id, simpler)
        changes.append({**check.as_dict(), "refit_model": simpler})
    return changes


def pose_uncertainty(recon, *, refine_focal: bool, refine_extra: bool) -> dict:
    """How well the model knows its relative poses, over every pair valid under the protocol's
    rule (before any sampling): median sigmas and the share less certain than the first
    scoring threshold. Recorded, not a reason to reject: `pairs.max_translation_sigma_deg`
    is the option that drops such pairs."""
    obs = colmap.observations(recon)
    sel = protocol.select_pairs(obs, max_pairs=0)
    names = sel.names(obs)
    if not names:
        return {"pairs": 0}
    sigmas = colmap.relative_pose_sigmas(recon, names, refine_focal=refine_focal, refine_extra=refine_extra)
    rows = [{"rotation_sigma_deg": s.rotation_deg, "translation_sigma_deg": s.translation_deg}
            for s in sigmas.pairs.values()]
    return {**uncertainty_summary(rows), "residual_sigma_px": round(sigmas.residual_sigma_px, 4)}


def run(scene: SceneDir, opts: GateOptions) -> StageResult:
    recon = colmap.read_model(scene.sfm_model_dir)
    fixed = intrinsics_fixed(scene)
    sharpness_rel = frame_sharpness(scene)
    soft = {n: v for n, v in sharpness_rel.items() if v < opts.soft_sharpness}
    initial = error_stats(recon)
    removed: list[dict] = []
    steps: list[dict] = []
    current = initial
    filtered_once = False
    budget = int(np.floor(opts.max_removed_fraction * initial.images))
    rejected = None

    def adjust() -> None:
        colmap.bundle_adjust(recon, refine_focal=opts.refine_focal and not fixed,
                             refine_extra=opts.refine_distortion and not fixed)

    failing = [c for c in cameras.check_cameras(recon) if not c.plausible]
    with colmap.colmap_log(scene.stage_log_path("gate")):
        while failing or current.mean >= opts.max_mean_error or weak_images(current, opts):
            if len(steps) >= opts.max_steps:
                rejected = f"still {current.mean:.3f} px after {len(steps)} steps"
                break
            if failing:
                if fixed:
                    rejected = ("the given intrinsics (held fixed) are implausible: "
                                + "; ".join(c.reason() for c in failing))
                    break
                before = current
                changes = _refit_cameras(recon, failing)
                if not changes:
                    rejected = ("; ".join(c.reason() for c in failing) + ", and no simpler model with distortion is "
                                "left to refit it with (one without would hide the lens's distortion in the poses)")
                    break
                adjust()
                current = error_stats(recon)
                steps.append({"reason": "implausible_camera", "cameras": changes, "removed_images": [],
                              "images_removed": 0, "observations_removed": before.observations - current.observations,
                              "observations_filtered": 0, "before": before.as_dict(), "after": current.as_dict()})
                log.info("gate: step %d refit %s; %.3f -> %.3f px", len(steps),
                         ", ".join(f"camera {c['camera_id']} {c['model']} -> {c['refit_model']}" for c in changes),
                         before.mean, current.mean)
                failing = [c for c in cameras.check_cameras(recon) if not c.plausible]
                continue
            if weak := weak_images(current, opts):
                names, why = weak, "few_observations"  # however small its error
            else:
                names, why = choose_removal(current, soft, opts)
            filtered = 0
            if not names and filtered_once:
                # Observations were filtered already and no image stands out: give up the worst image.
                names, why = [max(current.per_image, key=current.per_image.get)], "highest_error"
            if len(removed) + len(names) > budget:
                problem = (f"{len(names)} images have fewer than {opts.min_image_observations} observations"
                           if why == "few_observations" else
                           f"mean reprojection error {current.mean:.3f} px >= {opts.max_mean_error:g} px")
                rejected = (f"{problem} and passing would remove more than {opts.max_removed_fraction:.0%} "
                            f"of {initial.images} images")
                break
            before = current
            if names:
                colmap.deregister_images(recon, names)
                adjust()
            else:
                # No single image is bad: filter observations as COLMAP's mapper does, then drop
                # images that lost most of their observations (their pose is no longer supported).
                counts = current.per_image_observations  # the model has not changed since
                filtered = colmap.filter_observations(recon, opts.max_observation_error)
                after = _observation_counts(recon)
                names = sorted(n for n, c in counts.items() if after.get(n, 0) < 0.5 * c)
                why = "lost_observations" if names else "filter_observations"
                if len(removed) + len(names) > budget:
                    rejected = (f"filtering observations above {opts.max_observation_error:g} px leaves "
                                f"{len(names)} images with under half their observations")
                    break
                colmap.deregister_images(recon, names)
                adjust()
                filtered_once = True
            for name in names:
                soft.pop(name, None)
                removed.append({"name": name, "reason": why, "image_error": round(before.per_image[name], 4),
                                "sharpness_rel": sharpness_rel.get(name)})
            current = error_stats(recon)
            failing = [c for c in cameras.check_cameras(recon) if not c.plausible]
            step = {"reason": why, "removed_images": names, "images_removed": len(names),
                    "observations_removed": before.observations - current.observations,
                    "observations_filtered": filtered, "before": before.as_dict(), "after": current.as_dict()}
            steps.append(step)
            log.info("gate: step %d (%s) removed %d images, %d observations; %.3f -> %.3f px", len(steps),
                     why, len(names), step["observations_removed"], before.mean, current.mean)
    passed = rejected is None
    uncertainty = pose_uncertainty(recon, refine_focal=opts.refine_focal and not fixed,
                                   refine_extra=opts.refine_distortion and not fixed) if passed else None
    checks = {c.camera_id: c.as_dict() for c in cameras.check_cameras(recon)}
    report = {"passed": passed, "threshold_px": opts.max_mean_error, "error": "undistorted (published) model",
              "initial": initial.as_dict(), "final": current.as_dict(), "removed": removed, "steps": steps,
              "rejected": rejected, "intrinsics_fixed": fixed, "pose_uncertainty": uncertainty,
              # The distorted cameras the published PINHOLE ones are made from, with the rule's
              # verdict: validate checks the rule again from these parameters.
              "cameras": [{**c, "check": checks[c["camera_id"]]} for c in colmap.camera_summaries(recon)
                          if c["camera_id"] in checks],
              "per_image_error": {k: round(v, 4) for k, v in sorted(current.per_image.items())}}
    with atomic_dir(scene.gated_model_dir) as tmp:
        if passed:
            colmap.write_model(recon, tmp)
    atomic_write_json(scene.gate_report_path, report)
    scene.update_meta(gate={k: report[k] for k in ("passed", "threshold_px", "initial", "final", "removed",
                                                   "rejected", "cameras")})
    stats = {"passed": passed, "error_before": round(initial.mean, 4), "error_after": round(current.mean, 4),
             "images_before": initial.images, "images_after": current.images, "images_removed": len(removed),
             "observations_removed": initial.observations - current.observations}
    if uncertainty and uncertainty["pairs"]:
        stats["share_translation_uncertain"] = uncertainty["share_translation_uncertain"]
    if not passed:
        lens = cameras.wide_lens_hint(recon)
        return StageResult("rejected", stats, f"reprojection gate failed: {rejected}" + (f"; {lens}" if lens else ""))
    return StageResult("done", stats)

