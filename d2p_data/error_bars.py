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
   that is nearly right, the detector's bias, rolling shutter, the camera turning while the
   shutter is open). A shared displacement turns a camera by an angle s; two cameras give a pair
   sqrt(2) s, for its rotation and for its direction alike. s is the feature backend's systematic_deg
   (backends/), an angle whatever the lens: measured, the angle is what holds across focal lengths
   (a calibrated 1379 px camera, rendered 560 px and 300 px fisheye lenses, docs/stages.md), where
   a fixed count of pixels made a wide lens's bars five times too wide. A learned detector run on
   a downscaled image (1024 px of a 1536 px image) displaces by the downscale as many more.

The covariance counts one focal length per camera whose fx and fy agree (io/colmap/published_sigmas.py,
SQUARE_PIXEL_TOLERANCE), as the cameras the gate adjusted have one. Scenes gated before these
rules (no principal point record) get none of the three changes, so their bars recompute as they
were published; scenes gated before the floor was an angle (no gate.systematic_deg record) get
the floor of pixels they were published with (LEGACY_SYSTEMATIC_PX).

Both extra terms are angles computed from scene.json alone (the gate's principal point record and
its distorted cameras, the sfm options), so `validate --deep` recomputes every bar from a package.

Images that declare they were rendered by an ideal camera (`sfm.rendered`, a synthetic scene)
have their principal point at the centre exactly, so no principal point term; the floor stays,
as a rendered video still displaces keypoints (compression, blur, the detector).

systematic_deg was calibrated on real scenes whose poses were measured without SfM, and checked
on others (cross-validated: fitted on one, scored on the rest; docs/stages.md, "Error bars",
holds the table): SIFT on Herz-Jesu-P8 (1.0 px at its 1379 px focal length, 0.04 deg), checked
on fountain-P11 and the rendered scenes; ALIKED + LightGlue on Herz-Jesu-P8 (1.5 px, 0.06 deg),
checked on fountain-P11.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import principal_point
from .backends import features
from .io import colmap

MAX_SYSTEMATIC_DEG = 10.0
# The floor as it was first published: pixels of the keypoint image, whatever the focal length.
LEGACY_SYSTEMATIC_PX = {"sift": 1.0, "aliked_lightglue": 1.5}


@dataclass(frozen=True)
class ErrorBarInputs:
    principal_point_tilt_deg: tuple[float, float]  # the point's sigma (x, y) as a tilt of every camera
    floor_deg: float  # sqrt(2) s
    square_pixels: bool = True  # one focal length per square-pixel camera in the covariance

    def record(self) -> dict:
        return {
            "principal_point_tilt_deg": [round(v, 8) for v in self.principal_point_tilt_deg],
            "floor_deg": round(self.floor_deg, 8),
            "square_pixels": self.square_pixels,
        }

    def arguments(self) -> tuple:
        """published_pair_sigmas's arguments after the model and the pairs."""
        return self.principal_point_tilt_deg, self.floor_deg, self.square_pixels


def _backend(sfm_options: dict):
    """The recorded feature backend; ValueError (validate reports it) for one not registered."""
    name = sfm_options.get("feature_backend")
    if not isinstance(name, str) or name not in features.REGISTRY:
        raise ValueError(f"scene.json's options.sfm name no known feature backend ({name!r})")
    return features.get(name)


def rendered(sfm_options: dict) -> bool:
    """Whether the recorded sfm options declare the images rendered by an ideal camera (sfm.rendered)."""
    return sfm_options.get("rendered") is True


def _per_backend(value, sfm_options: dict, image_size: tuple[int, int]) -> float:
    """The backend's value (value(backend)), times the downscale of the image its keypoints
    were found on. ValueError where the options name no known backend and image size."""
    backend = _backend(sfm_options)
    per_keypoint = value(backend)
    side = backend.recorded_keypoint_side(sfm_options)
    if per_keypoint is None or not isinstance(side, int) or isinstance(side, bool) or side <= 0:
        raise ValueError(
            f"scene.json's options.sfm name no known feature backend and image size "
            f"({sfm_options.get('feature_backend')!r}, {side!r})"
        )
    long_side = max(image_size)
    return per_keypoint * long_side / min(long_side, side)


def systematic_deg(sfm_options: dict, image_size: tuple[int, int]) -> float:
    """The floor's shared displacement s (deg) of a published image of `image_size`, for the
    feature backend and keypoint image size the recorded sfm options name."""
    value = _per_backend(lambda backend: backend.systematic_deg, sfm_options, image_size)
    if not (math.isfinite(value) and 0 <= value <= MAX_SYSTEMATIC_DEG):
        raise ValueError(f"a systematic keypoint error of {value!r} deg")
    return value


def systematic_px(systematic: float, focal_px: float) -> float:
    """The angle s as pixels of a camera of focal length focal_px (the principal point's decision)."""
    return math.tan(math.radians(systematic)) * focal_px


def floor_deg(systematic: float) -> float:
    """The floor of a pair's rotation and direction sigma (deg): sqrt(2) s."""
    return math.sqrt(2.0) * systematic


def _adjusted_camera(meta: dict):
    """The camera the gate adjusted (scene.json gate.cameras; the median focal length where
    there are several), as (focal px, width, height)."""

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
    sfm_options = (meta.get("options") or {}).get("sfm") or {}
    tilt = tuple(math.degrees(v / focal) for v in sigma)
    if "systematic_deg" not in gate:  # gated when the floor was pixels
        legacy = _per_backend(lambda backend: LEGACY_SYSTEMATIC_PX.get(backend.name), sfm_options, (width, height))
        return ErrorBarInputs(tilt, floor_deg(math.degrees(legacy / focal)))
    systematic = systematic_deg(sfm_options, (width, height))
    recorded = gate["systematic_deg"]
    if not (
        isinstance(recorded, (int, float))
        and not isinstance(recorded, bool)
        and math.isclose(recorded, systematic, rel_tol=1e-6, abs_tol=1e-9)
    ):
        raise ValueError(f"gate.systematic_deg is {recorded!r}, not the {systematic:g} deg the sfm options give")
    return ErrorBarInputs(tilt, floor_deg(systematic))
