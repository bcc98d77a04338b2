"""Plausible cameras: the rule every published camera meets, and the simpler models a failing
camera is refit with.

A camera model can reach a sub-pixel reprojection error with a distortion no lens has: on
`sfm/sacre_coeur` with a camera per photo, k2 between -36 and -152 bent the edges of four
photos back towards their centre, and their undistorted images came out twice the size, as
mirror balls. Such a camera is only defined where it has observations; it is no reference.

The rule, on the distorted camera the model was adjusted with:

- **invertible over the whole image**: along every direction from the principal point, the
  distorted image radius grows with the undistorted one until it leaves the image. Where it
  stops growing inside the image, two rays meet at one pixel (a fold-over) and undistortion
  has no single answer;
- **close to its size when undistorted**: COLMAP's undistorter (the form D2P publishes) keeps
  the pixel count within [MIN_AREA_RATIO, MAX_AREA_RATIO] of the original's.

The gate refits a failing camera with the next simpler model (SIMPLER), and rejects the
scene when the simplest model with distortion fails too; `validate` checks the same rule on
the cameras recorded in the published scene.json.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .io import colmap

MAX_AREA_RATIO = 1.25
MIN_AREA_RATIO = 0.8
# Refit order: each model keeps the parameters of the next (f, cx, cy, then k1).
# A fisheye camera is refit within its family: no rectilinear model follows a 120-150 deg lens.
# Each family ends at its simplest model *with* distortion: when even one distortion parameter
# folds over or swells the image, the lens bends more than the family can describe, and a
# camera without distortion would only hide it (a fisheye orbit refit to SIMPLE_PINHOLE passed
# the error gate at 0.93 px as a 130 deg pinhole, its poses bent by the distortion it ignored).
SIMPLER = {
    "FULL_OPENCV": "OPENCV",
    "OPENCV": "RADIAL",
    "RADIAL": "SIMPLE_RADIAL",
    "THIN_PRISM_FISHEYE": "OPENCV_FISHEYE",
    "OPENCV_FISHEYE": "RADIAL_FISHEYE",
    "RADIAL_FISHEYE": "SIMPLE_RADIAL_FISHEYE",
}
# Directions and radial steps of the invertibility scan; rays up to 80 deg off the axis.
_DIRECTIONS = 72
_STEPS = 2000
_MAX_RAY_ANGLE_DEG = 80.0
# A fisheye image reaches further off the axis; its scan is uniform in angle, up to 89.5 deg.
_MAX_FISHEYE_RAY_ANGLE_DEG = 89.5


@dataclass(frozen=True)
class CameraCheck:
    camera_id: int
    model: str
    invertible: bool
    area_ratio: float
    undistorted_size: tuple[int, int] = (0, 0)  # (width, height) COLMAP's undistorter gives it

    @property
    def plausible(self) -> bool:
        return self.invertible and MIN_AREA_RATIO <= self.area_ratio <= MAX_AREA_RATIO

    def reason(self) -> str:
        if not self.invertible:
            return f"camera {self.camera_id} ({self.model}): the distortion folds over inside the image"
        return (
            f"camera {self.camera_id} ({self.model}): undistorted it has {self.area_ratio:.2f}x the pixels "
            f"of the original (allowed {MIN_AREA_RATIO:g}-{MAX_AREA_RATIO:g}x)"
        )

    def as_dict(self) -> dict:
        return {
            "camera_id": self.camera_id,
            "model": self.model,
            "invertible": self.invertible,
            "undistorted_area_ratio": round(self.area_ratio, 4),
            "plausible": self.plausible,
        }


def invertible(camera) -> bool:
    """Whether the distorted radius grows monotonically along every direction until the
    image border (see the module docstring)."""
    if colmap.camera_is_undistorted(camera):
        return True
    width, height = camera.width, camera.height
    cx, cy = camera.principal_point_x, camera.principal_point_y
    if colmap.is_fisheye(camera):
        radii = np.tan(np.radians(np.linspace(0.0, _MAX_FISHEYE_RAY_ANGLE_DEG, _STEPS)[1:]))
    else:
        radii = np.linspace(0.0, np.tan(np.radians(_MAX_RAY_ANGLE_DEG)), _STEPS)[1:]
    for theta in np.linspace(0.0, 2 * np.pi, _DIRECTIONS, endpoint=False):
        direction = np.array([np.cos(theta), np.sin(theta)])
        rays = np.c_[radii[:, None] * direction, np.ones(len(radii))]
        pixels = colmap.project_normalised(camera, rays)
        along = (pixels - [cx, cy]) @ direction
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] <= width) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height)
        # The scan covers the image along this direction up to the first point outside it.
        outside = np.flatnonzero(~inside)
        if outside.size == 0:
            return False  # the image edge is beyond 80 deg off the axis: no real lens here
        covered = along[: outside[0] + 1]
        if np.any(np.diff(covered) <= 0):
            return False
    return True


def check_camera(camera) -> CameraCheck:
    width, height = colmap.undistorted_size(camera)
    return CameraCheck(
        int(camera.camera_id),
        colmap.camera_model_name(camera),
        invertible(camera),
        width * height / float(camera.width * camera.height),
        (width, height),
    )


def check_cameras(recon) -> list[CameraCheck]:
    """The rule on every camera that a registered image uses."""
    return [check_camera(recon.cameras[cid]) for cid in colmap.cameras_in_use(recon)]


def check_recorded(record: dict) -> CameraCheck:
    """The rule on a camera recorded as {camera_id, model, width, height, params}."""
    return check_camera(colmap.camera_from_record(record))


# Bounds a recorded camera must meet before any geometry runs on it: COLMAP's undistorter
# walks the image border, so a crafted width of 1e9 would run for hours.
MAX_IMAGE_SIDE = 1 << 15  # 32768 px: 8K video is 7680
MAX_FOCAL_PER_SIDE = 100.0  # a focal length of 100x the image side is a 0.6 deg field of view
MAX_DISTORTION_PARAM = 1e3


def record_problem(record: dict, published_size: tuple[int, int]) -> str | None:
    """Why a recorded source camera {camera_id, model, width, height, params} is absurd, or
    None: sizes and parameters of the right type and count, finite, within bounds, and the
    camera's pixel count within the plausibility rule's ratio of the published (undistorted)
    camera it became; all checked without building a camera."""
    import math

    cid = record.get("camera_id")
    width, height, params = record.get("width"), record.get("height"), record.get("params")
    sizes_ok = all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_IMAGE_SIDE for v in (width, height))
    if not sizes_ok:
        return f"camera {cid}: size {width!r} x {height!r} is not two whole numbers in 1..{MAX_IMAGE_SIDE}"
    if not isinstance(params, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in params
    ):
        return f"camera {cid}: params are not a list of finite numbers"
    try:
        info = colmap.camera_model_info(str(record.get("model")))
    except ValueError as exc:
        return f"camera {cid}: {exc}"
    if len(params) != len(info.names):
        return f"camera {cid}: {record.get('model')} takes {len(info.names)} parameters, the record has {len(params)}"
    side = max(width, height)
    if not all(0 < params[i] <= MAX_FOCAL_PER_SIDE * side for i in info.focal):
        return f"camera {cid}: focal length outside (0, {MAX_FOCAL_PER_SIDE:g} x the image side]"
    cx, cy = (params[i] for i in info.principal_point)
    if not (0 <= cx <= width and 0 <= cy <= height):
        return f"camera {cid}: principal point ({cx:g}, {cy:g}) outside the {width}x{height} image"
    extra = [v for i, v in enumerate(params) if i not in info.focal and i not in info.principal_point]
    if any(abs(v) > MAX_DISTORTION_PARAM for v in extra):
        return f"camera {cid}: a distortion parameter beyond +-{MAX_DISTORTION_PARAM:g}"
    ratio = published_size[0] * published_size[1] / float(width * height)
    if not (MIN_AREA_RATIO * 0.5 <= ratio <= MAX_AREA_RATIO * 2):
        return (
            f"camera {cid}: {width}x{height} cannot have become the published {published_size[0]}x"
            f"{published_size[1]} camera by undistortion"
        )
    return None


# A rectilinear model (RADIAL, OPENCV, ...) fitted to a wider field than this is most likely an
# action camera's fisheye mode: on a synthetic 122 deg fisheye orbit RADIAL fitted 120.6 deg
# and the gate could not bring it under 1 px.
WIDE_LENS_FOV_DEG = 100.0


_FISHEYE_FIX = "set sfm.camera_model to RADIAL_FISHEYE or OPENCV_FISHEYE (ingest --camera-model)"


def wide_lens_hint(recon) -> str | None:
    """For a rejected model: when a camera in use has a rectilinear model over a wider field
    than WIDE_LENS_FOV_DEG, or an implausible distortion (what a rectilinear model fits to a
    fisheye's image: k1 -1.35, 1.47x the pixels undistorted, on the synthetic 122 deg orbit where
    only two frames registered), a sentence naming the lens and the models that follow it."""
    for cid in colmap.cameras_in_use(recon):
        camera = recon.cameras[cid]
        if colmap.is_fisheye(camera):
            continue
        name = colmap.camera_model_name(camera)
        horizontal, vertical = colmap.field_of_view_deg(camera)
        if max(horizontal, vertical) > WIDE_LENS_FOV_DEG:
            return (
                f"camera {cid} ({name}) spans {horizontal:.0f} x {vertical:.0f} deg: a wide (fisheye) lens that "
                f"a rectilinear model cannot follow; {_FISHEYE_FIX}"
            )
        check = check_camera(camera)
        if not check.plausible:
            return (
                f"{check.reason()}: a rectilinear model fits such a distortion to a wide (fisheye) lens; if the "
                f"footage is from one, {_FISHEYE_FIX}"
            )
    return None
