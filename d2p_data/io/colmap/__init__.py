"""The only package that calls pycolmap: feature extraction, matching, mapping, bundle
adjustment, undistortion, model I/O and COLMAP's own log. pycolmap's API moves between
releases; keeping every call here keeps the churn in one place. Callers use this package's
names (`from d2p_data.io import colmap; colmap.read_model(...)`), never its modules.

_runtime.py: the import, the version, COLMAP's log; database.py: a database from images to
matches and mapping; model.py: a reconstruction's files, cameras, errors and editing;
undistortion.py: PINHOLE images and model; _isolated.py: COLMAP's threaded writers in a child process;
views.py: read-only arrays of a reconstruction for the evaluator, the pair rule and anonymise;
covariance.py: the uncertainty of relative poses from the bundle adjustment's covariance;
intrinsics.py: the principal point fitted where the images constrain it, the model under other assumptions;
published_sigmas.py: the published error bar of a pair.
"""

from ._runtime import (
    version, colmap_log,
)
from .database import (
    CameraSettings, SiftSettings, extract_sift, create_database, import_images, database_images,
    write_features, read_features, write_matches_and_verify, match_exhaustive, match_pairs_file,
    map_incremental, map_global, set_mapping_cameras, FOCAL_PRIORS, DatabaseImageStats, database_image_stats, two_view_configurations, pair_verification,
    raw_matches, sift_device, CHUNKS, ITEMS_PER_THREAD,
)
from .model import (
    CameraModelInfo, camera_model_info, read_model, write_model, SharedObservations,
    shared_observations, baseline_to_depth, point_cloud, triangulation_angles, cameras_in_use,
    camera_model_name, camera_is_undistorted, project_normalised, undistorted_camera,
    undistorted_size, camera_from_record, radial_displacement, reprojection_errors,
    as_pinhole, deregister_images, filter_observations, bundle_adjust, camera_summaries, world_from_cam_poses,
    FISHEYE_MODELS, is_fisheye, is_fisheye_model, copy_model, change_camera_model, undistort_options, field_of_view_deg,
)
from .undistortion import undistort
from .intrinsics import (
    PrincipalPointFit, principal_point_fit, assumption_variant,
)
from .covariance import PairSigma, PoseSigmas, noisy_adjusted_copy, relative_pose_sigmas
from .published_sigmas import published_pair_sigmas
from .views import (
    PosedImage, posed_images, ImagePoints, image_points, observations,
)

__all__ = [
    "CHUNKS", "FISHEYE_MODELS", "FOCAL_PRIORS", "set_mapping_cameras", "CameraModelInfo", "CameraSettings", "DatabaseImageStats", "ITEMS_PER_THREAD",
    "ImagePoints", "PairSigma", "PrincipalPointFit", "assumption_variant", "principal_point_fit", "PoseSigmas", "PosedImage", "SharedObservations", "SiftSettings", "baseline_to_depth",
    "as_pinhole", "bundle_adjust", "camera_from_record", "camera_is_undistorted", "camera_model_info",
    "camera_model_name", "camera_summaries", "change_camera_model", "copy_model", "is_fisheye_model", "cameras_in_use", "colmap_log", "create_database",
    "database_image_stats", "database_images", "deregister_images", "field_of_view_deg", "extract_sift",
    "filter_observations", "image_points", "is_fisheye", "import_images", "map_global", "map_incremental",
    "match_exhaustive", "match_pairs_file", "noisy_adjusted_copy", "observations", "point_cloud", "posed_images", "published_pair_sigmas",
    "project_normalised", "radial_displacement", "raw_matches", "read_features", "read_model",
    "relative_pose_sigmas", "reprojection_errors", "shared_observations", "sift_device", "triangulation_angles",
    "two_view_configurations", "pair_verification", "undistort", "undistort_options", "undistorted_camera", "undistorted_size", "version",
    "world_from_cam_poses", "write_features", "write_matches_and_verify", "write_model",
]
