"""The inputs of a published pair's error bar besides the model itself, from the scene's record:
one home for the pairs stage that writes the bars and `validate --deep` that recomputes them.

A pair's bar (io/colmap/covariance.py, published_pair_sigmas) adds in quadrature:

1. the bundle adjustment's covariance (independent pixel noise, scaled by the residuals);
2. the principal point's share: the pair's move when the point moves by its standard
   deviation, measured or assumed (d2p_data/principal_point.py);
3. a floor for what no residual shows: keypoints displaced together, per image (a lens model
   that is nearly right, the detector's bias on a downscaled image, rolling shutter). A shared
   displacement of s px tilts a camera by s / f; two cameras give a pair sqrt(2) s / f, for its
   rotation and for its direction alike. s is SYSTEMATIC_PX of the feature backend, in pixels of
   the image the keypoints were found on (a learned detector at 1024 px on a 1536 px image
   displaces by 1.5x as many published pixels).

SYSTEMATIC_PX was calibrated on real scenes whose poses were measured without SfM, and checked
on others (cross-validated: fitted on one, scored on the rest; docs/stages.md, "Error bars",
holds the table): SIFT on Herz-Jesu-P8, checked on fountain-P11 and the rendered scenes;
ALIKED + LightGlue on Herz-Jesu-P8, checked on fountain-P11 and the rendered hedges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import principal_point

SYSTEMATIC_PX = {"sift": 1.0, "aliked_lightglue": 1.5}
MAX_SYSTEMATIC_PX = 1000.0


@dataclass(frozen=True)
class ErrorBarInputs:
    principal_point_sigma_px: tuple[float, float]
    systematic_px: float  # in pixels of the published image

    def record(self) -> dict:
        return {"principal_point_sigma_px": list(self.principal_point_sigma_px),
                "systematic_px": round(self.systematic_px, 6)}


def keypoint_image_side(sfm_options: dict) -> int | None:
    """The longest side of the image the backend found keypoints on (its max_image_size)."""
    backend = sfm_options.get("feature_backend")
    if backend == "sift":
        return sfm_options.get("max_image_size")
    return (sfm_options.get("aliked_lightglue") or {}).get("max_image_size")


def systematic_px(sfm_options: dict, image_size: tuple[int, int]) -> float:
    """The floor's shared displacement s in pixels of a published image of `image_size`, for the
    feature backend and image size the recorded sfm options name. ValueError where they name none."""
    per_keypoint = SYSTEMATIC_PX.get(sfm_options.get("feature_backend"))
    side = keypoint_image_side(sfm_options)
    if per_keypoint is None or not isinstance(side, int) or isinstance(side, bool) or side <= 0:
        raise ValueError(f"scene.json's options.sfm name no known feature backend and image size "
                         f"({sfm_options.get('feature_backend')!r}, {side!r})")
    long_side = max(image_size)
    value = per_keypoint * long_side / min(long_side, side)
    if not (math.isfinite(value) and 0 <= value <= MAX_SYSTEMATIC_PX):
        raise ValueError(f"a systematic keypoint error of {value!r} px")
    return value


def floor_deg(systematic: float, focal_px: float) -> float:
    """The floor of a pair's rotation and direction sigma (deg): sqrt(2) s / f."""
    return math.degrees(math.sqrt(2.0) * systematic / focal_px)


def inputs(meta: dict, image_size: tuple[int, int]) -> ErrorBarInputs:
    """The scene's error-bar inputs for published images of `image_size` (width, height); a scene
    gated before these terms existed (no principal point record) gets neither. Raises ValueError
    on a record that cannot be used (validate reports it)."""
    pp = tuple(principal_point.recorded_sigma(meta))
    gate = meta.get("gate") if isinstance(meta, dict) else None
    if not isinstance(gate, dict) or "principal_point" not in gate:
        return ErrorBarInputs(pp, 0.0)
    return ErrorBarInputs(pp, systematic_px((meta.get("options") or {}).get("sfm") or {}, image_size))
