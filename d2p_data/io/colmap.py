"""The only module that calls pycolmap: feature extraction, matching, mapping, bundle
adjustment, undistortion, model I/O and COLMAP's own log. pycolmap's API moves between
releases; keeping every call here keeps the churn in one place."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MissingDependencyError, StageError
from ..parallel import resolve_threads
from ..protocol import Observations


def _pycolmap():
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise MissingDependencyError("pycolmap is not installed", hint="pip install 'pycolmap>=4.2'") from exc
    return pycolmap


def version() -> str:
    from importlib.metadata import version as installed_version

    return installed_version("pycolmap")  # without importing it: `frames` alone stays quick


_current_log: list[Path] = []


@contextlib.contextmanager
def _native_stderr_to_log() -> Iterator[None]:
    """Some pycolmap calls (bundle_adjustment) log straight to stderr whatever glog's flags
    say; point file descriptor 2 at the current COLMAP log while they run."""
    if not _current_log:
        yield
        return
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    with open(_current_log[-1], "a", encoding="utf-8") as target:
        os.dup2(target.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


@contextlib.contextmanager
def colmap_log(path: Path) -> Iterator[None]:
    """Send COLMAP's glog output to `path` (appended) instead of the console."""
    pc = _pycolmap()
    logging = pc.logging
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = path.parent / f".{path.stem}-colmap."
    saved = (logging.logtostderr, logging.alsologtostderr, logging.stderrthreshold)
    logging.logtostderr = False
    logging.alsologtostderr = False
    logging.stderrthreshold = 3  # FATAL only: errors come back to us as values or exceptions
    for level in (logging.WARNING, logging.ERROR, logging.FATAL):
        logging.set_log_destination(level, "")
    logging.set_log_destination(logging.INFO, str(prefix))
    _current_log.append(Path(f"{prefix}native"))
    try:
        yield
    finally:
        logging.set_log_destination(logging.INFO, "")  # closes the file
        _current_log.pop()
        logging.logtostderr, logging.alsologtostderr, logging.stderrthreshold = saved
        with open(path, "a", encoding="utf-8") as out:
            for part in sorted(path.parent.glob(prefix.name + "*")):
                out.write(part.read_text(encoding="utf-8", errors="replace"))
                part.unlink()


@dataclass(frozen=True)
class CameraSettings:
    """How the image reader creates the scene's camera(s)."""

    model: str
    single_camera: bool
    params: str = ""  # COLMAP's ImageReader.camera_params: "" estimates them from the image size


@dataclass(frozen=True)
class SiftSettings:
    camera: CameraSettings
    max_image_size: int
    max_num_features: int
    num_threads: int


def _reader(camera: CameraSettings):
    pc = _pycolmap()
    reader = pc.ImageReaderOptions()
    reader.camera_model = camera.model
    reader.camera_params = camera.params
    mode = pc.CameraMode.SINGLE if camera.single_camera else pc.CameraMode.PER_IMAGE
    return reader, mode


# Extraction and matching run in chunks so a progress bar can follow them (COLMAP's calls
# report nothing until they end). A chunk gives the same features and matches as one call:
# every image and every pair is computed on its own (the orbit demo's database, matched
# exhaustively, as one pair list and in chunks of 50 pairs: identical rows). A chunk holds
# several items per thread: a call's threads share its items, so a chunk of one image ran on
# one core (a 6-frame 1080p scene took 24 s to extract instead of 13).
CHUNKS = 20
ITEMS_PER_THREAD = {"images": 4, "pairs": 32}


def _chunks(items: Sequence, threads: int, kind: str) -> list[Sequence]:
    size = max(1, -(-len(items) // CHUNKS), ITEMS_PER_THREAD[kind] * max(1, threads))
    return [items[k:k + size] for k in range(0, len(items), size)]


def extract_sift(database: Path, image_dir: Path, names: Sequence[str], s: SiftSettings,
                 on_progress: Callable[[int], None] | None = None) -> None:
    """SIFT features of the named images; on_progress(n) after every n images."""
    pc = _pycolmap()
    # Images first, one at a time in name order: the threaded extractor would number them in
    # the order its threads finish, and image ids decide the mapper's choices downstream.
    import_images(database, image_dir, names, s.camera)
    options = pc.FeatureExtractionOptions()
    options.max_image_size = s.max_image_size
    options.num_threads = resolve_threads(s.num_threads)
    options.sift.max_num_features = s.max_num_features
    reader, mode = _reader(s.camera)
    for chunk in _chunks(sorted(names), options.num_threads, "images"):
        pc.extract_features(database, image_dir, image_names=list(chunk), camera_mode=mode,
                            reader_options=reader, extraction_options=options, device=pc.Device.cpu)
        if on_progress:
            on_progress(len(chunk))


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
    return CameraModelInfo(tuple(n.strip() for n in camera.params_info.split(",")),
                           tuple(camera.focal_length_idxs()), tuple(camera.principal_point_idxs()))


def create_database(database: Path) -> None:
    """An empty COLMAP database with its tables."""
    pc = _pycolmap()
    with contextlib.closing(pc.Database.open(database)):
        pass


def import_images(database: Path, image_dir: Path, names: Sequence[str],
                  camera: CameraSettings) -> dict[str, tuple[int, int, int]]:
    """Create the camera(s), frames and images (no features), in name order (so image ids
    follow the names); returns name -> (image_id, width, height) of the images' cameras."""
    pc = _pycolmap()
    reader, mode = _reader(camera)
    create_database(database)  # import_images needs the file and its tables
    pc.import_images(database, image_dir, camera_mode=mode, image_names=sorted(names), options=reader)
    return database_images(database)


def database_images(database: Path) -> dict[str, tuple[int, int, int]]:
    """name -> (image_id, width, height of its camera)."""
    pc = _pycolmap()
    with contextlib.closing(pc.Database.open(database)) as db:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        return {img.name: (img.image_id, cameras[img.camera_id].width, cameras[img.camera_id].height)
                for img in db.read_all_images()}


_DESCRIPTOR_TYPES = {"aliked-n16rot": "ALIKED_N16ROT", "aliked-n32": "ALIKED_N32"}


def write_features(database: Path, features: dict[int, tuple[np.ndarray, np.ndarray]], extractor: str) -> None:
    """Keypoints ([N, 2] in COLMAP image coordinates: the top-left corner of the first pixel is 0)
    and float descriptors per image id, with the descriptor type COLMAP knows them by."""
    pc = _pycolmap()
    kind = getattr(pc.FeatureExtractorType, _DESCRIPTOR_TYPES.get(extractor, "UNDEFINED"))
    with contextlib.closing(pc.Database.open(database)) as db:
        for image_id, (keypoints, descriptors) in features.items():
            db.write_keypoints(image_id, np.ascontiguousarray(keypoints, dtype=np.float32))
            floats = pc.FeatureDescriptorsFloat(kind, np.ascontiguousarray(descriptors, dtype=np.float32))
            db.write_descriptors(image_id, pc.FeatureDescriptors.from_float(floats))


def read_features(database: Path, image_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints [N, 2] (COLMAP coordinates) and float descriptors written by write_features."""
    pc = _pycolmap()
    with contextlib.closing(pc.Database.open(database)) as db:
        keypoints = np.asarray(db.read_keypoints(image_id))[:, :2]
        descriptors = np.asarray(db.read_descriptors(image_id).to_float().data)
    return keypoints, descriptors


def write_matches_and_verify(database: Path, matches: dict[tuple[int, int], np.ndarray],
                             names: dict[int, str], pairs_path: Path) -> None:
    """Store raw matches per image pair, then COLMAP's geometric verification of those pairs
    (the same verification the SIFT path runs after matching)."""
    pc = _pycolmap()
    with contextlib.closing(pc.Database.open(database)) as db:
        for (id0, id1), pair_matches in matches.items():
            db.write_matches(id0, id1, np.ascontiguousarray(pair_matches, dtype=np.uint32))
    pairs_path.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in matches), encoding="utf-8")
    _, verification = _matching_options(-1)  # verification runs on COLMAP's own thread pool
    pc.verify_matches(database, pairs_path, options=verification)


def _matching_options(num_threads: int):
    pc = _pycolmap()
    matching = pc.FeatureMatchingOptions()
    matching.num_threads = resolve_threads(num_threads)
    verification = pc.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    return matching, verification


def match_exhaustive(database: Path, num_threads: int, on_progress: Callable[[int], None] | None = None) -> None:
    """Every pair of the database's images (in image id order, as COLMAP's exhaustive matcher)."""
    ids = sorted((image_id, name) for name, (image_id, _, _) in database_images(database).items())
    pairs = [(a[1], b[1]) for k, a in enumerate(ids) for b in ids[k + 1:]]
    _match_pairs(database, pairs, num_threads, on_progress)


def match_pairs_file(database: Path, pairs_path: Path, num_threads: int,
                     on_progress: Callable[[int], None] | None = None) -> None:
    """Match the image pairs listed (one 'name1 name2' per line) in pairs_path."""
    lines = Path(pairs_path).read_text(encoding="utf-8").splitlines()
    _match_pairs(database, [tuple(line.split()[:2]) for line in lines if line.strip()], num_threads, on_progress)


def _match_pairs(database: Path, pairs: Sequence[tuple[str, str]], num_threads: int,
                 on_progress: Callable[[int], None] | None) -> None:
    pc = _pycolmap()
    matching, verification = _matching_options(num_threads)
    with tempfile.TemporaryDirectory(prefix="d2p-pairs-") as tmp:
        listed = Path(tmp) / "pairs.txt"
        for chunk in _chunks(pairs, resolve_threads(num_threads), "pairs"):
            listed.write_text("".join(f"{a} {b}\n" for a, b in chunk), encoding="utf-8")
            pairing = pc.ImportedPairingOptions()
            pairing.match_list_path = listed
            pc.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                                 verification_options=verification, device=pc.Device.cpu)
            if on_progress:
                on_progress(len(chunk))


# Every bundle adjustment runs on one thread. Ceres sums a multi-threaded problem's
# Jacobian blocks in the order its threads finish, so above COLMAP's 50,000 residuals (where
# it starts using threads) the same model came out different run after run (the orbit demo's
# model, adjusted 4 times with 2 threads: 4 different files; with 1 thread: identical).
# Mapping and the gate cost the same as before on scenes of D2P's size (docs/stages.md).
_BA_THREADS = 1


def map_incremental(database: Path, image_dir: Path, output_dir: Path, *, seed: int,
                    refine_intrinsics: bool = True, on_image=None) -> dict[int, Any]:
    pc = _pycolmap()
    pc.set_random_seed(seed)
    options = pc.IncrementalPipelineOptions()
    options.num_threads = _BA_THREADS
    options.random_seed = seed
    options.ba_refine_focal_length = refine_intrinsics
    options.ba_refine_extra_params = refine_intrinsics
    options.ba_refine_principal_point = False
    return pc.incremental_mapping(database, image_dir, output_dir, options=options,
                                  next_image_callback=on_image)


def map_global(database: Path, image_dir: Path, output_dir: Path, *, seed: int,
               refine_intrinsics: bool = True) -> dict[int, Any]:
    pc = _pycolmap()
    pc.set_random_seed(seed)
    options = pc.GlobalPipelineOptions()
    options.num_threads = _BA_THREADS
    options.random_seed = seed
    ba = options.mapper.bundle_adjustment
    ba.refine_focal_length = refine_intrinsics
    ba.refine_extra_params = refine_intrinsics
    ba.refine_principal_point = False
    return pc.global_mapping(database, image_dir, output_dir, options=options)


def read_model(path: Path):
    """A COLMAP model folder; a binary model is checked record by record first
    (io/model_files.py), so a crafted file fails in seconds instead of exhausting memory."""
    from .model_files import check_binary_model, has_binary_model

    pc = _pycolmap()
    if not path.is_dir():
        raise StageError("COLMAP model folder is missing", path=path)
    if has_binary_model(path):
        problems = check_binary_model(path)
        if problems:
            raise StageError("malformed COLMAP model: " + "; ".join(problems[:3]), path=path)
    return pc.Reconstruction(path)


def write_model(recon, path: Path) -> None:
    path.mkdir(parents=True, exist_ok=True)
    recon.write(path)


@dataclass(frozen=True)
class DatabaseImageStats:
    name: str
    num_keypoints: int
    num_verified_pairs: int
    max_inliers: int


def database_image_stats(database: Path) -> list[DatabaseImageStats]:
    """Per image: keypoints, verified pairs and the best pair's inlier count (to say why an image failed)."""
    pc = _pycolmap()
    with contextlib.closing(pc.Database.open(database)) as db:
        images = {img.image_id: img.name for img in db.read_all_images()}
        verified = {i: 0 for i in images}
        best = {i: 0 for i in images}
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, tvg in zip(pair_ids, geometries):
            n = len(tvg.inlier_matches)
            if n == 0:
                continue
            for image_id in pc.pair_id_to_image_pair(pair_id):
                verified[image_id] += 1
                best[image_id] = max(best[image_id], n)
        return [DatabaseImageStats(name, db.num_keypoints_for_image(i), verified[i], best[i])
                for i, name in sorted(images.items(), key=lambda kv: kv[1])]


def two_view_configurations(database: Path) -> dict[str, int]:
    """How many verified pairs COLMAP labelled with each two-view configuration (CALIBRATED,
    PLANAR_OR_PANORAMIC, ...). Evidence only: a plane seen with parallax and a rotating camera
    both come out PLANAR_OR_PANORAMIC."""
    pc = _pycolmap()
    with contextlib.closing(pc.Database.open(database)) as db:
        _, geometries = db.read_two_view_geometries()
    counts: dict[str, int] = {}
    for g in geometries:
        if len(g.inlier_matches) > 0:
            name = pc.TwoViewGeometryConfiguration(g.config).name
            counts[name] = counts.get(name, 0) + 1
    return dict(sorted(counts.items()))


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
        for b in ids[k + 1:]:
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
        pairs, np.array([camera.principal_point_x, camera.principal_point_y]) if camera else np.zeros(2),
        float(np.hypot(camera.width, camera.height) / 2) if camera else 1.0,
        float(camera.mean_focal_length()) if camera else 1.0,
        float(np.median(used_errors)) if used_errors else 0.0)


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
    return (xyz, np.array([recon.points3D[p].track.length() for p in ids], np.int64),
            np.array([recon.points3D[p].error for p in ids], np.float64))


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


def undistorted_camera(camera):
    """The PINHOLE camera COLMAP's undistorter (default options, as the undistort stage runs
    it) makes of `camera`."""
    pc = _pycolmap()
    return pc.undistort_camera(pc.UndistortCameraOptions(), camera)


def undistorted_size(camera) -> tuple[int, int]:
    undistorted = undistorted_camera(camera)
    return int(undistorted.width), int(undistorted.height)


def camera_from_record(record: dict):
    """A camera from {camera_id, model, width, height, params} (camera_summaries' form)."""
    pc = _pycolmap()
    camera = pc.Camera.create_from_model_name(int(record["camera_id"]), str(record["model"]), 1.0,
                                              int(record["width"]), int(record["height"]))
    params = [float(v) for v in record["params"]]
    if len(params) != len(camera.params):
        raise ValueError(f"camera {record['camera_id']}: {record['model']} takes {len(camera.params)} "
                         f"parameters, the record has {len(params)}")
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


def simplify_camera(recon, camera_id: int, model: str) -> None:
    """Give camera `camera_id` the simpler COLMAP model `model`, keeping the focal length,
    the principal point and the leading distortion parameters it shares with the old one."""
    pc = _pycolmap()
    camera = recon.cameras[camera_id]
    target = pc.Camera.create_from_model_name(camera_id, model, camera.mean_focal_length(),
                                              camera.width, camera.height)
    params = np.array(target.params, dtype=np.float64)
    params[list(target.focal_length_idxs())] = camera.mean_focal_length()
    params[list(target.principal_point_idxs())] = [camera.principal_point_x, camera.principal_point_y]
    old_extra, new_extra = list(camera.extra_params_idxs()), list(target.extra_params_idxs())
    for new_i, old_i in zip(new_extra, old_extra):
        params[new_i] = camera.params[old_i]
    camera.model = target.model
    camera.params = params.tolist()


# ---- model statistics and editing (gate) ----------------------------------------------

def reprojection_errors(recon, *, undistorted: bool = False) -> dict[str, np.ndarray]:
    """Per registered image name: the reprojection error (px) of each of its observations.

    undistorted: measured in the PINHOLE model COLMAP's undistorter makes of this one (the
    published model): observations go through the camera's inverse distortion into the
    undistorted camera, as the undistorter moves them, and the errors are that camera's
    pixels. It is the error `validate` measures on a package."""
    errors: dict[str, np.ndarray] = {}
    points = recon.points3D
    # A camera without distortion is its own undistorted camera: measured as it is.
    pinhole = {cid: undistorted_camera(cam) for cid, cam in recon.cameras.items()
               if not camera_is_undistorted(cam)} if undistorted else {}
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        obs = [(p.xy, points[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        if not obs:
            errors[image.name] = np.zeros(0)
            continue
        xy = np.array([o[0] for o in obs], dtype=np.float64)
        xyz = np.array([o[1] for o in obs], dtype=np.float64)
        cam = (image.cam_from_world().matrix() @ np.c_[xyz, np.ones(len(xyz))].T).T
        if image.camera_id in pinhole:
            target = pinhole[image.camera_id]
            xy = target.img_from_cam(np.c_[image.camera.cam_from_img(xy), np.ones(len(xy))],
                                     check_cheirality=False)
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
    return [{"camera_id": int(cid), "model": cam.model.name, "width": int(cam.width),
             "height": int(cam.height), "params": [float(v) for v in cam.params]}
            for cid, cam in sorted(recon.cameras.items())]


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

def undistort(model_dir: Path, image_dir: Path, work_dir: Path, num_threads: int) -> tuple[Path, Path]:
    """Undistort to PINHOLE; returns (images folder, sparse folder) inside work_dir."""
    pc = _pycolmap()
    pc.undistort_images(work_dir, model_dir, image_dir, output_type="COLMAP",
                        num_threads=resolve_threads(num_threads))
    images, sparse = work_dir / "images", work_dir / "sparse"
    if not images.is_dir() or not sparse.is_dir():
        raise StageError("COLMAP undistortion wrote no images/sparse folders", path=work_dir)
    for extra in ("stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"):
        target = work_dir / extra
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    return images, sparse


# ---- evaluator access -------------------------------------------------------------------

@dataclass(frozen=True)
class PosedImage:
    """One registered image as the evaluator needs it: intrinsics, size, world->camera pose."""

    name: str
    camera_model: str
    params: tuple[float, ...]
    width: int
    height: int
    R: np.ndarray  # cam_from_world rotation
    t: np.ndarray  # cam_from_world translation

    def pinhole_K(self) -> np.ndarray | None:
        """The 3x3 intrinsics when the camera has no distortion (a PINHOLE or SIMPLE_PINHOLE
        camera, or a distortion model with all its coefficients 0); None otherwise."""
        p = self.params
        if self.camera_model == "PINHOLE":
            fx, fy, cx, cy = p
        elif self.camera_model == "SIMPLE_PINHOLE":
            fx = fy = p[0]
            cx, cy = p[1:3]
        elif self.camera_model in ("SIMPLE_RADIAL", "RADIAL") and not any(p[3:]):
            fx = fy = p[0]
            cx, cy = p[1:3]
        elif self.camera_model == "OPENCV" and not any(p[4:]):
            fx, fy, cx, cy = p[:4]
        else:
            return None
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def posed_images(recon) -> dict[str, PosedImage]:
    out = {}
    for image_id in sorted(recon.reg_image_ids()):
        image = recon.image(image_id)
        cam = image.camera
        pose = image.cam_from_world()
        out[image.name] = PosedImage(image.name, cam.model.name, tuple(float(v) for v in cam.params),
                                     int(cam.width), int(cam.height), np.array(pose.rotation.matrix()),
                                     np.asarray(pose.translation, dtype=np.float64).copy())
    return out


def raw_matches(database: Path, pairs: Sequence[tuple[str, str]]) -> dict[tuple[str, str], np.ndarray]:
    """(name1, name2) -> (M, 4) [x1, y1, x2, y2] of the matcher's matches before geometric
    verification (the estimators under test do their own robust fitting)."""
    pc = _pycolmap()
    out = {}
    with contextlib.closing(pc.Database.open(database)) as db:
        ids = {img.name: img.image_id for img in db.read_all_images()}
        keypoints: dict[int, np.ndarray] = {}

        def kp(image_id: int) -> np.ndarray:
            if image_id not in keypoints:
                keypoints[image_id] = np.asarray(db.read_keypoints(image_id))[:, :2]
            return keypoints[image_id]

        for a, b in pairs:
            ia, ib = ids[a], ids[b]
            m = np.asarray(db.read_matches(ia, ib)).reshape(-1, 2) if db.exists_matches(ia, ib) else np.zeros((0, 2), int)
            out[(a, b)] = np.hstack([kp(ia)[m[:, 0]], kp(ib)[m[:, 1]]]).astype(np.float64)
    return out


@dataclass(frozen=True)
class ImagePoints:
    """One image's observations that have a 3D point, as parallel arrays."""

    xy: np.ndarray  # (M, 2) pixel positions
    views: np.ndarray  # (M,) how many images see the point (track length)
    parallax: np.ndarray  # (M,) widest angle (deg) between two of the point's viewing rays
    ids: np.ndarray  # (M,) the point's id
    error: np.ndarray  # (M,) the point's mean reprojection error (px)

    @classmethod
    def empty(cls) -> ImagePoints:
        return cls(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))


def image_points(recon) -> dict[str, ImagePoints]:
    """name -> its observations with a 3D point: how many images see each point, and the
    widest angle between two of its viewing rays. Static structure has both; a point that moved
    with the camera (a companion walking along) is triangulated, if at all, with almost
    parallel rays."""
    centres = {i: np.asarray(recon.image(i).projection_center(), np.float64) for i in recon.reg_image_ids()}
    per_point: dict[int, tuple[int, float]] = {}  # point id -> (views, parallax in degrees)
    for pid, point in recon.points3D.items():
        ids = [el.image_id for el in point.track.elements if el.image_id in centres]
        rays = np.array([centres[i] for i in ids]) - point.xyz
        rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
        cos = np.clip(rays @ rays.T, -1.0, 1.0)
        per_point[pid] = (point.track.length(), float(np.degrees(np.arccos(cos.min()))) if len(ids) > 1 else 0.0)
    out = {}
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        xy, views, angle, ids, error = [], [], [], [], []
        for p in image.get_observation_points2D():
            xy.append(p.xy)
            n, a = per_point[p.point3D_id]
            views.append(n)
            angle.append(a)
            ids.append(p.point3D_id)
            error.append(recon.points3D[p.point3D_id].error)
        out[image.name] = ImagePoints(np.array(xy, np.float64).reshape(-1, 2), np.array(views, np.int64),
                                      np.array(angle, np.float64), np.array(ids, np.int64),
                                      np.array(error, np.float64))
    return out


def observations(recon) -> Observations:
    """Every observation of the registered images as flat arrays (the pair rule's input),
    images in id order, one observation per 3D point and image."""
    image_ids = sorted(recon.reg_image_ids())
    point_index = {pid: k for k, pid in enumerate(sorted(recon.point3D_ids()))}
    names, sizes, img, pts, xy = [], [], [], [], []
    for n, image_id in enumerate(image_ids):
        image = recon.image(image_id)
        names.append(image.name)
        sizes.append((image.camera.width, image.camera.height))
        seen = {}
        for p in image.get_observation_points2D():  # only keypoints with a 3D point
            seen[point_index[p.point3D_id]] = p.xy  # one observation per point, as a dict does
        img.extend([n] * len(seen))
        pts.extend(seen.keys())
        xy.extend(seen.values())
    return Observations(names, np.array(sizes, np.float64).reshape(-1, 2), np.array(img, np.int64),
                        np.array(pts, np.int64), np.array(xy, np.float64).reshape(-1, 2), len(point_index))
