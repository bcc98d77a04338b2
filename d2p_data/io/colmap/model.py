"""A COLMAP reconstruction: model files, cameras, statistics, reprojection errors, editing,
bundle adjustment, undistortion."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import StageError
from ..model_files import check_binary_model, has_binary_model
from ._isolated import write_failure
from ._runtime import _BA_THREADS, _native_stderr_to_log, _pycolmap


@dataclass(frozen=True)
class CameraModelInfo:
    """A COLMAP camera model's parameters: their names in COLMAP's order, which are focal
    lengths and which the principal point."""

    names: tuple[str, ...]
    focal: tuple[int, ...]
    principal_point: tuple[int, ...]


def camera_model_info(model: str) -> CameraModelInfo:
    pc = _pycolmap()
    try:
        camera = pc.Camera.create_from_model_name(1, model, 1.0, 2, 2)
    except (ValueError, RuntimeError) as exc:
        raise ValueError(f"unknown COLMAP camera model {model!r}") from exc
    return CameraModelInfo(
        tuple(n.strip() for n in camera.params_info.split(",")),
        tuple(camera.focal_length_idxs()),
        tuple(camera.principal_point_idxs()),
    )


def read_model(path: Path):
    """A COLMAP model folder; a binary model is checked record by record first
    (io/model_files.py), so a crafted file fails in seconds instead of exhausting memory."""

    pc = _pycolmap()
    if not path.is_dir():
        raise StageError("COLMAP model folder is missing", path=path)
    if has_binary_model(path):
        problems = check_binary_model(path)
        if problems:
            raise StageError("malformed COLMAP model: " + "; ".join(problems[:3]), path=path)
    try:
        return pc.Reconstruction(path)
    except (RuntimeError, ValueError, IndexError, KeyError) as exc:  # what the checks above cannot foresee
        raise StageError(f"COLMAP could not read the model ({_colmap_words(exc)})", path=path) from None


def _colmap_words(exc: Exception) -> str:
    """pycolmap's message without C++ container names or a Python exception class."""
    text = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
    if not text or "unordered_map" in text or "map::at" in text or isinstance(exc, KeyError):
        return "a record refers to another that the model does not hold"
    return text


def write_model(recon, path: Path) -> None:
    """The model's binary files, read back: COLMAP's writer does not check its streams, so a
    full disk or a file-size limit left a truncated images.bin behind a successful call."""

    path.mkdir(parents=True, exist_ok=True)
    try:
        recon.write(path)
    except RuntimeError as exc:
        raise write_failure(path, "writing the model", str(exc)) from None
    problems = check_binary_model(path)
    if problems:
        raise write_failure(path, "writing the model", "; ".join(problems[:2]))


@dataclass(frozen=True)
class SharedObservations:
    """Pixel observations of the same 3D points in pairs of images (one shared camera)."""

    pairs: list[tuple[np.ndarray, np.ndarray]]
    principal_point: np.ndarray
    half_diagonal: float
    focal: float
    median_error: float  # the model's median reprojection error over these observations


def shared_observations(recon, max_pairs: int, max_points: int, min_shared: int) -> SharedObservations:
    """Image pairs sharing at least min_shared points, the ones sharing most first (ties by
    image ids), each with at most max_points of them spread over the point ids."""
    ids = sorted(recon.reg_image_ids())
    per_image = reprojection_errors(recon)  # in the order of the image's points2D with a 3D point
    observed: dict[int, dict[int, np.ndarray]] = {}
    errors: dict[int, dict[int, float]] = {}
    for image_id in ids:
        image = recon.image(image_id)
        points = [p for p in image.points2D if p.has_point3D()]
        observed[image_id] = {p.point3D_id: np.asarray(p.xy, np.float64) for p in points}
        errors[image_id] = dict(zip((p.point3D_id for p in points), per_image[image.name].tolist()))
    candidates = []
    for k, a in enumerate(ids):
        for b in ids[k + 1 :]:
            shared = sorted(observed[a].keys() & observed[b].keys())
            if len(shared) >= min_shared:
                candidates.append((-len(shared), a, b, shared))
    candidates.sort(key=lambda c: c[:3])
    pairs, used_errors = [], []
    for _, a, b, shared in candidates[:max_pairs]:
        chosen = shared[:: max(1, len(shared) // max_points)][:max_points]
        pairs.append((np.array([observed[a][p] for p in chosen]), np.array([observed[b][p] for p in chosen])))
        used_errors.extend(errors[a][p] for p in chosen)
        used_errors.extend(errors[b][p] for p in chosen)
    camera = recon.image(ids[0]).camera if ids else None
    return SharedObservations(
        pairs,
        np.array([camera.principal_point_x, camera.principal_point_y]) if camera else np.zeros(2),
        float(np.hypot(camera.width, camera.height) / 2) if camera else 1.0,
        float(camera.mean_focal_length()) if camera else 1.0,
        float(np.median(used_errors)) if used_errors else 0.0,
    )


def baseline_to_depth(recon) -> float:
    """Largest distance between two camera centres over the median depth of the points in
    the cameras that see them: about 0 for a camera that only turns, of order 1 for an orbit."""
    centres = np.array([recon.image(i).projection_center() for i in recon.reg_image_ids()], np.float64)
    if len(centres) < 2:
        return 0.0
    depths = []
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        xyz = np.array([recon.points3D[p.point3D_id].xyz for p in image.get_observation_points2D()], np.float64)
        if xyz.size:
            depths.append((image.cam_from_world().matrix() @ np.c_[xyz, np.ones(len(xyz))].T)[2])
    if not depths:
        return 0.0
    depth = float(np.median(np.concatenate(depths)))
    spread = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=2)))
    return spread / depth if depth > 0 else 0.0


def point_cloud(recon) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 3D points in id order: (P, 3) positions, (P,) track lengths, (P,) mean reprojection
    errors (px), aligned with triangulation_angles."""
    ids = list(recon.point3D_ids())
    xyz = np.array([recon.points3D[p].xyz for p in ids], np.float64).reshape(-1, 3)
    return (
        xyz,
        np.array([recon.points3D[p].track.length() for p in ids], np.int64),
        np.array([recon.points3D[p].error for p in ids], np.float64),
    )


def triangulation_angles(recon) -> np.ndarray:
    """(P,) per 3D point, the largest angle (deg) between the rays of the cameras observing it.

    Found in two passes (the ray farthest from the first ray, then the ray farthest from
    that one), which gives the largest pairwise angle for the tracks of an SfM model."""
    centres = {i: np.asarray(recon.image(i).projection_center()) for i in recon.reg_image_ids()}
    ids = list(recon.point3D_ids())
    if not ids:
        return np.zeros(0)
    xyz = np.array([recon.points3D[p].xyz for p in ids])
    owner, origin = [], []
    for k, p in enumerate(ids):
        for element in recon.points3D[p].track.elements:
            owner.append(k)
            origin.append(centres[element.image_id])
    owner_a = np.array(owner)
    rays = xyz[owner_a] - np.array(origin)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    first = np.zeros_like(xyz)
    first[owner_a[::-1]] = rays[::-1]  # the first ray of every point
    dots = np.einsum("ij,ij->i", rays, first[owner_a])
    order = np.lexsort((dots, owner_a))
    starts = np.r_[0, np.flatnonzero(np.diff(owner_a[order])) + 1]
    farthest = np.zeros_like(xyz)
    farthest[owner_a[order][starts]] = rays[order][starts]
    min_dot = np.ones(len(ids))
    np.minimum.at(min_dot, owner_a, np.einsum("ij,ij->i", rays, farthest[owner_a]))
    return np.degrees(np.arccos(np.clip(min_dot, -1.0, 1.0)))


# ---- cameras ------------------------------------------------------------------------------


def cameras_in_use(recon) -> list[int]:
    """Ids of the cameras of the registered images, sorted."""
    return sorted({recon.image(i).camera_id for i in recon.reg_image_ids()})


def camera_model_name(camera) -> str:
    return camera.model.name


def camera_is_undistorted(camera) -> bool:
    return camera.model.name in ("SIMPLE_PINHOLE", "PINHOLE")


def project_normalised(camera, rays: np.ndarray) -> np.ndarray:
    """(N, 3) rays in the camera frame -> (N, 2) pixels through the camera's distortion."""
    return camera.img_from_cam(np.ascontiguousarray(rays, dtype=np.float64), check_cheirality=False)


# Lenses wider than a rectilinear model reaches (action cameras' Wide and SuperView modes).
FISHEYE_MODELS = (
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "OPENCV_FISHEYE",
    "THIN_PRISM_FISHEYE",
    "RAD_TAN_THIN_PRISM_FISHEYE",
    "FOV",
)


def is_fisheye(camera) -> bool:
    return camera.model.name in FISHEYE_MODELS


def is_fisheye_model(name: str) -> bool:
    return name in FISHEYE_MODELS


def copy_model(recon):
    """An independent copy of a reconstruction (to try an edit on)."""
    return _pycolmap().Reconstruction(recon)


def undistort_options(camera):
    """COLMAP's undistorter options for `camera`, the published view's policy. Rectilinear
    models: COLMAP's defaults (the focal length kept, the valid region's inscribed rectangle).
    Fisheye models: the same view, whose periphery a pinhole stretches to 1.5-2.5x the
    pixels at 100-150 deg, scaled down (max_image_size) to at most the original's pixel count:
    the whole field the pinhole can show, at the original resolution's budget."""
    pc = _pycolmap()
    options = pc.UndistortCameraOptions()
    if is_fisheye(camera):
        full = pc.undistort_camera(options, camera)
        ratio = full.width * full.height / float(camera.width * camera.height)
        if ratio > 1.0:
            options.max_image_size = int(max(full.width, full.height) / np.sqrt(ratio))
    return options


def field_of_view_deg(camera) -> tuple[float, float]:
    """(horizontal, vertical) angle between the rays through the middles of opposite image
    edges, through the camera's distortion."""
    edges = np.array(
        [
            [0, camera.height / 2],
            [camera.width, camera.height / 2],
            [camera.width / 2, 0],
            [camera.width / 2, camera.height],
        ],
        np.float64,
    )
    rays = np.c_[camera.cam_from_img(edges), np.ones(4)]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return (
        float(np.degrees(np.arccos(np.clip(rays[0] @ rays[1], -1, 1)))),
        float(np.degrees(np.arccos(np.clip(rays[2] @ rays[3], -1, 1)))),
    )


def undistorted_camera(camera):
    """The PINHOLE camera COLMAP's undistorter (with undistort_options, as the undistort stage
    runs it) makes of `camera`."""
    pc = _pycolmap()
    return pc.undistort_camera(undistort_options(camera), camera)


def undistorted_size(camera) -> tuple[int, int]:
    undistorted = undistorted_camera(camera)
    return int(undistorted.width), int(undistorted.height)


def camera_from_record(record: dict):
    """A camera from {camera_id, model, width, height, params} (camera_summaries' form)."""
    pc = _pycolmap()
    camera = pc.Camera.create_from_model_name(
        int(record["camera_id"]), str(record["model"]), 1.0, int(record["width"]), int(record["height"])
    )
    params = [float(v) for v in record["params"]]
    if len(params) != len(camera.params):
        raise ValueError(
            f"camera {record['camera_id']}: {record['model']} takes {len(camera.params)} "
            f"parameters, the record has {len(params)}"
        )
    camera.params = params
    return camera


def radial_displacement(record: dict, samples: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """A camera record's distortion along the image's x axis: undistorted radii (px) from the
    principal point to the farthest corner, and the distorted radius minus each (px). Zero
    everywhere for a pinhole camera."""
    cam = camera_from_record(record)
    cx, cy = cam.principal_point_x, cam.principal_point_y
    corner = max(np.hypot(x - cx, y - cy) for x in (0, record["width"]) for y in (0, record["height"]))
    radius = np.linspace(0.0, corner, samples)
    rays = np.stack([radius / float(cam.focal_length_x), np.zeros_like(radius), np.ones_like(radius)], axis=1)
    pixels = project_normalised(cam, rays)
    return radius, np.hypot(pixels[:, 0] - cx, pixels[:, 1] - cy) - radius


def change_camera_model(recon, camera_id: int, model: str) -> None:
    """Give camera `camera_id` the COLMAP model `model`, keeping the focal length, the principal
    point and the leading distortion parameters it shares with the old one; a richer model's
    further parameters start at zero (the gate's refit to a simpler model, sfm's step from the
    model it mapped with to the one asked for)."""
    pc = _pycolmap()
    camera = recon.cameras[camera_id]
    target = pc.Camera.create_from_model_name(camera_id, model, camera.mean_focal_length(), camera.width, camera.height)
    params = np.array(target.params, dtype=np.float64)
    params[list(target.focal_length_idxs())] = camera.mean_focal_length()
    params[list(target.principal_point_idxs())] = [camera.principal_point_x, camera.principal_point_y]
    old_extra, new_extra = list(camera.extra_params_idxs()), list(target.extra_params_idxs())
    for new_i, old_i in zip(new_extra, old_extra):
        params[new_i] = camera.params[old_i]
    camera.model = target.model
    camera.params = params.tolist()


def as_pinhole(recon) -> list[int]:
    """Rewrite every rectilinear camera without distortion as the PINHOLE camera it is:
    SIMPLE_PINHOLE (fx = fy), and SIMPLE_RADIAL, RADIAL, OPENCV, ... whose distortion terms are
    all zero (a calibrated camera given with k = 0 and held). COLMAP's undistorter leaves a
    camera without distortion in its own model, and D2P publishes PINHOLE. A fisheye model is
    left as it is (its projection is not a pinhole's, whatever its terms). Returns the cameras
    rewritten."""
    pc = _pycolmap()
    changed = []
    for camera_id, camera in sorted(recon.cameras.items()):
        name = camera_model_name(camera)
        extra = [float(camera.params[i]) for i in camera.extra_params_idxs()]
        if name == "PINHOLE" or is_fisheye(camera) or any(v != 0.0 for v in extra):
            continue
        fx, fy = float(camera.focal_length_x), float(camera.focal_length_y)
        cx, cy = float(camera.principal_point_x), float(camera.principal_point_y)
        camera.model = pc.Camera.create_from_model_name(camera_id, "PINHOLE", fx, camera.width, camera.height).model
        camera.params = [fx, fy, cx, cy]
        changed.append(int(camera_id))
    return changed


# ---- model statistics and editing (gate) ----------------------------------------------


def observations_in_camera(recon):
    """Per registered image, in id order: (image, the 3D point id of each observation, its pixel
    (N x 2), its point in the camera's frame (N x 3)); empty arrays for an image without any."""
    points = recon.points3D
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        obs = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
        ids = np.array([o[1] for o in obs], dtype=np.int64)
        xy = np.array([o[0] for o in obs], dtype=np.float64).reshape(-1, 2)
        xyz = np.array([points[int(i)].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
        cam = (image.cam_from_world().matrix() @ np.c_[xyz, np.ones(len(xyz))].T).T
        yield image, ids, xy, cam


def reprojection_errors(recon, *, undistorted: bool = False) -> dict[str, np.ndarray]:
    """Per registered image name: the reprojection error (px) of each of its observations.

    undistorted: measured in the PINHOLE model COLMAP's undistorter makes of this one (the
    published model): observations go through the camera's inverse distortion into the
    undistorted camera, as the undistorter moves them, and the errors are that camera's
    pixels. It is the error `validate` measures on a package."""
    errors: dict[str, np.ndarray] = {}
    # A camera without distortion is its own undistorted camera: measured as it is.
    pinhole = (
        {cid: undistorted_camera(cam) for cid, cam in recon.cameras.items() if not camera_is_undistorted(cam)}
        if undistorted
        else {}
    )
    for image, _, xy, cam in observations_in_camera(recon):
        if not len(xy):
            errors[image.name] = np.zeros(0)
            continue
        if image.camera_id in pinhole:
            target = pinhole[image.camera_id]
            xy = target.img_from_cam(np.c_[image.camera.cam_from_img(xy), np.ones(len(xy))], check_cheirality=False)
            proj = target.img_from_cam(cam, check_cheirality=False)
        else:
            proj = image.camera.img_from_cam(cam, check_cheirality=False)
        errors[image.name] = np.linalg.norm(proj - xy, axis=1)
    return errors


def deregister_images(recon, names: Sequence[str]) -> None:
    """Remove images (their frames) from the model; their observations go with them."""
    pc = _pycolmap()
    manager = pc.ObservationManager(recon)
    for name in names:
        image = recon.find_image_with_name(name)
        if image is not None and image.has_pose:
            manager.deregister_frame(image.frame_id)


def filter_observations(recon, max_error: float, min_tri_angle_deg: float = 1.5) -> int:
    """Drop observations above max_error px and points with too small an angle; returns how many."""
    pc = _pycolmap()
    manager = pc.ObservationManager(recon)
    return int(manager.filter_all_points3D(max_error, min_tri_angle_deg))


def bundle_adjust(recon, *, refine_focal: bool, refine_extra: bool) -> None:
    pc = _pycolmap()
    options = pc.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_extra_params = refine_extra
    options.print_summary = False
    options.ceres.solver_options.num_threads = _BA_THREADS
    with _native_stderr_to_log():
        pc.bundle_adjustment(recon, options)


def camera_summaries(recon) -> list[dict[str, Any]]:
    return [
        {
            "camera_id": int(cid),
            "model": cam.model.name,
            "width": int(cam.width),
            "height": int(cam.height),
            "params": [float(v) for v in cam.params],
        }
        for cid, cam in sorted(recon.cameras.items())
    ]


def world_from_cam_poses(recon) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (R_world_from_cam (3,3), camera centre (3,)) for every registered image."""
    out = {}
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        cam_from_world = image.cam_from_world()
        R = cam_from_world.rotation.matrix()
        out[image.name] = (R.T, np.asarray(image.projection_center(), dtype=np.float64))
    return out


# ---- undistortion ---------------------------------------------------------------------

# ---- evaluator access -------------------------------------------------------------------
