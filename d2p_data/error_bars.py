"""The inputs of a published pair's error bar besides the model itself, from the scene's record:
one home for the pairs stage that writes the bars and `validate --deep` that recomputes them.

A pair's bar (io/colmap/published_sigmas.py) adds in quadrature:

1. the bundle adjustment's covariance (independent pixel noise, scaled by the residuals);
2. the principal point's share: its standard deviation, measured or assumed
   (d2p_data/principal_point.py), is a tilt of every camera by sigma / f (f of the camera the
   model was adjusted with, where the point lives: a fisheye's, not its undistorted view's),
   and the pair moves as its two cameras turn together (R -> D R D^T, t -> D t). Checked
   against re-adjusting the model with the point moved, on Herz-Jesu-P8: the same size;
3. a floor for what no residual shows: keypoints displaced together, per image (a lens model
   that is nearly right, the detector's bias on a downscaled image, rolling shutter). A shared
   displacement of s px tilts a camera by s / f; two cameras give a pair sqrt(2) s / f, for its
   rotation and for its direction alike. s is SYSTEMATIC_PX of the feature backend, in pixels of
   the image the keypoints were found on (a learned detector at 1024 px on a 1536 px image
   displaces by 1.5x as many pixels of the image).

The covariance counts one focal length per camera whose fx and fy agree (io/colmap/published_sigmas.py,
SQUARE_PIXEL_TOLERANCE), as the cameras the gate adjusted have one. Scenes gated before these
rules (no principal point record) get none of the three changes, so their bars recompute as they
were published.

Both extra terms are angles computed from scene.json alone (the gate's principal point record and
its distorted cameras, the sfm options), so `validate --deep` recomputes every bar from a package.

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
    principal_point_tilt_deg: tuple[float, float]  # the point's sigma (x, y) as a tilt of every camera
    floor_deg: float  # sqrt(2) s / f
    square_pixels: bool = True  # one focal length per square-pixel camera in the covariance

    def record(self) -> dict:
        return {"principal_point_tilt_deg": [round(v, 8) for v in self.principal_point_tilt_deg],
                "floor_deg": round(self.floor_deg, 8), "square_pixels": self.square_pixels}

    def arguments(self) -> tuple:
        """published_pair_sigmas's arguments after the model and the pairs."""
        return self.principal_point_tilt_deg, self.floor_deg, self.square_pixels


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


def _adjusted_camera(meta: dict):
    """The camera the gate adjusted (scene.json gate.cameras; the median focal length where
    there are several), as (focal px, width, height)."""
    from .io import colmap

    records = (meta.get("gate") or {}).get("cameras") or []
    if not records or not isinstance(records, list):
        raise ValueError("scene.json's gate section records no camera")
    try:
        cameras = [colmap.camera_from_record(r) for r in records]
    except Exception as exc:  # a record pycolmap will not build: validate reports it
        raise ValueError(f"scene.json's gate cameras cannot be read ({exc})") from None
    focal = sorted(float(c.mean_focal_length()) for c in cameras)[len(cameras) // 2]
    if not (math.isfinite(focal) and focal > 0):
        raise ValueError(f"scene.json's gate camera has a focal length of {focal!r}")
    return focal, int(cameras[0].width), int(cameras[0].height)


def inputs(meta: dict) -> ErrorBarInputs:
    """The scene's error-bar inputs, from scene.json alone; a scene gated before these terms
    existed (no principal point record) gets neither. Raises ValueError on a record that cannot
    be used (validate reports it)."""
    gate = meta.get("gate") if isinstance(meta, dict) else None
    if not isinstance(gate, dict) or "principal_point" not in gate:
        return ErrorBarInputs((0.0, 0.0), 0.0, square_pixels=False)
    sigma = principal_point.recorded_sigma(meta)
    focal, width, height = _adjusted_camera(meta)
    systematic = systematic_px((meta.get("options") or {}).get("sfm") or {}, (width, height))
    return ErrorBarInputs(tuple(math.degrees(v / focal) for v in sigma), floor_deg(systematic, focal))
