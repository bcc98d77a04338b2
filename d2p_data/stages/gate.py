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

The procedure (removal steps, camera refits, the principal point) is d2p_data/gating.py's,
which sfm also runs on each mapper's model. Every step records what it removed and the error
before and after; the principal point's decision and standard deviation (d2p_data/principal_point.py)
are recorded too, and every pair's error bar carries the latter.

A model that passes also records how well it knows its relative poses (`pose_uncertainty`:
the bundle adjustment's covariance over every valid pair, io/colmap/covariance.py): the
share of pairs whose translation direction is less certain than 1 deg. The error gate
cannot see this (a pair of frames a few centimetres apart has a tiny reprojection error and
an almost arbitrary translation direction); it is recorded, and the pairs stage can drop
such pairs (pairs.max_translation_sigma_deg).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import cameras, error_bars, protocol
from ..errors import UndeterminedPosesError
from ..gating import ErrorStats, GateOptions, GateOutcome, error_stats, gate_model
from ..io import colmap
from ..io.frames_index import relative_sharpness
from ..io.fsutil import atomic_dir, atomic_write_json
from ..log import get_logger
from ..pose_uncertainty import uncertainty_summary
from ..scene import SceneDir
from .base import StageResult

log = get_logger(__name__)
# 5: the principal point refined where the images constrain it, its sigma in the error bars;
# 6: the point combined with a sourced prior of real cameras, its sigma scaled where the two disagree;
# 7: the point at the posterior's mode (refined between the candidates), the disagreement measured
# against the images' cost along a seen coordinate with the other held;
# 8: the images' spread measured by track (their likelihood tempered by it), the sigmas no longer
# scaled by the disagreement with the prior, the prior widened by its own uncertainty (1.35 -> 1.56 %)
VERSION = 8

__all__ = ["VERSION", "GateOptions", "ErrorStats", "error_stats", "outputs", "run", "pose_uncertainty"]


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.gated_model_dir, scene.gate_report_path]


def frame_sharpness(scene: SceneDir) -> dict[str, float]:
    """Sharpness of every kept frame relative to the scene median, as the frames stage measured it."""
    return relative_sharpness(scene.frames_index_path)


def intrinsics_fixed(sfm_options: dict) -> bool:
    """Whether sfm held the given intrinsics fixed (scene.json's recorded sfm options): the gate
    then holds them too."""
    return sfm_options.get("refine_intrinsics") is False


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
    rows = [
        {"rotation_sigma_deg": s.rotation_deg, "translation_sigma_deg": s.translation_deg}
        for s in sigmas.pairs.values()
    ]
    return {**uncertainty_summary(rows), "residual_sigma_px": round(sigmas.residual_sigma_px, 4)}


# What scene.json's gate section keeps of the report (the gate owns the section).
RECORDED = (
    "passed",
    "threshold_px",
    "initial",
    "final",
    "removed",
    "rejected",
    "cameras",
    "principal_point",
    "systematic_deg",
)


@dataclass(frozen=True)
class GateInputs:
    """What the gate takes from the scene's record besides the model: whether sfm held the
    intrinsics, the error bars' systematic displacement, whether the images were rendered."""

    fixed: bool
    systematic_deg: float
    systematic_px: float  # the same, as pixels of the mapped camera (the principal point's decision)
    rendered: bool

    @classmethod
    def of(cls, meta: dict, camera) -> GateInputs:
        sfm_options = (meta.get("options") or {}).get("sfm") or {}
        systematic = error_bars.systematic_deg(sfm_options, (camera.width, camera.height))
        return cls(
            intrinsics_fixed(sfm_options),
            systematic,
            error_bars.systematic_px(systematic, float(camera.mean_focal_length())),
            error_bars.rendered(sfm_options),
        )


def gate_report(outcome: GateOutcome, opts: GateOptions, inputs: GateInputs, uncertainty: dict | None) -> dict:
    """gate.json: the procedure's outcome, the distorted cameras with the plausibility rule's
    verdict (validate checks the rule again from these parameters), per-image errors."""
    recon, current = outcome.model, outcome.final
    checks = {c.camera_id: c.as_dict() for c in cameras.check_cameras(recon)}
    return {
        "passed": outcome.passed,
        "threshold_px": opts.max_mean_error,
        "error": "undistorted (published) model",
        "initial": outcome.initial.as_dict(),
        "final": current.as_dict(),
        "removed": outcome.removed,
        "steps": outcome.steps,
        "rejected": outcome.rejected,
        "intrinsics_fixed": inputs.fixed,
        "principal_point": outcome.principal_point,
        "systematic_deg": round(inputs.systematic_deg, 8),
        "pose_uncertainty": uncertainty,
        "cameras": [
            {**c, "check": checks[c["camera_id"]]} for c in colmap.camera_summaries(recon) if c["camera_id"] in checks
        ],
        "per_image_error": {k: round(v, 4) for k, v in sorted(current.per_image.items())},
    }


def stage_stats(outcome: GateOutcome, uncertainty: dict | None) -> dict:
    initial, current = outcome.initial, outcome.final
    stats = {
        "passed": outcome.passed,
        "error_before": round(initial.mean, 4),
        "error_after": round(current.mean, 4),
        "images_before": initial.images,
        "images_after": current.images,
        "images_removed": len(outcome.removed),
        "observations_removed": initial.observations - current.observations,
    }
    point = outcome.principal_point
    if point is not None:
        stats["principal_point"] = (
            "refined, moved {:.1f} px".format(float(np.hypot(*point["shift_px"])))
            if point["refined"]
            else "held at the centre"
        )
    if uncertainty and uncertainty["pairs"]:
        stats["share_translation_uncertain"] = uncertainty["share_translation_uncertain"]
    return stats


def run(scene: SceneDir, opts: GateOptions) -> StageResult:
    recon = colmap.read_model(scene.sfm_model_dir)
    inputs = GateInputs.of(scene.read_meta(), next(iter(recon.cameras.values())))
    with colmap.colmap_log(scene.stage_log_path("gate")):
        outcome = gate_model(
            recon,
            opts=opts,
            fixed=inputs.fixed,
            sharpness_rel=frame_sharpness(scene),
            systematic_px=inputs.systematic_px,
            rendered=inputs.rendered,
        )
    refine = not inputs.fixed
    uncertainty, undetermined = None, None
    if outcome.passed:
        try:
            uncertainty = pose_uncertainty(
                outcome.model, refine_focal=opts.refine_focal and refine, refine_extra=opts.refine_distortion and refine
            )
        except UndeterminedPosesError as exc:  # a rule the scene fails, reported like the others
            undetermined = exc.message
            outcome = dataclasses.replace(outcome, rejected=undetermined)
    report = gate_report(outcome, opts, inputs, uncertainty)
    with atomic_dir(scene.gated_model_dir) as tmp:
        if outcome.passed:
            colmap.write_model(outcome.model, tmp)
    atomic_write_json(scene.gate_report_path, report)
    record = {"gate": {k: report[k] for k in RECORDED}}
    stats = stage_stats(outcome, uncertainty)
    if undetermined is not None:
        return StageResult("rejected", stats, undetermined, record)
    if not outcome.passed:
        lens = cameras.wide_lens_hint(outcome.model)
        reason = f"reprojection gate failed: {outcome.rejected}" + (f"; {lens}" if lens else "")
        return StageResult("rejected", stats, reason, record)
    return StageResult("done", stats, record=record)
