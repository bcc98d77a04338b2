"""Intrinsics as measured quantities: the principal point fitted where the images constrain it,
and the model re-adjusted under another assumption about them.

COLMAP holds the principal point at the image centre (refining it in incremental mapping is
unstable). A real lens's centre is off by up to about a percent of the image: on Strecha's
fountain-P11 (calibrated, 1536 px) by 8 px, a 0.33 deg tilt of every camera that no residual
shows, since the poses absorb it. Two tools here:

- `principal_point_fit`: a copy of the model adjusted with the shared camera's principal point
  free, and that point's covariance from the adjustment's (intrinsics block, scaled by the
  residual variance as the pose sigmas are);
- `adjusted_at_principal_point`: a copy re-adjusted with the point moved to a given place and
  held there (the place the images and the prior agree on, d2p_data/principal_point.py);
- `assumption_variant`: a copy re-adjusted under another assumption (the principal point free or
  at the centre, another camera model), for crosscheck's sensitivity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import StageError
from ._runtime import _BA_THREADS, _native_stderr_to_log, _pycolmap
from .covariance import _residual_sigma, covariance_copy
from .model import change_camera_model, observations_in_camera, reprojection_errors


@dataclass(frozen=True)
class PrincipalPointFit:
    model: object  # the adjusted copy
    shift_px: tuple[float, float]  # fitted minus the model's principal point
    sigma_px: tuple[float, float]  # standard deviation of the fitted principal point; inf: not determined
    # the fitted point's 2x2 covariance (px^2, x then y); None where the images do not determine it
    covariance_px: tuple[tuple[float, float], tuple[float, float]] | None
    residual_sigma_px: float  # the per-coordinate noise the covariance is scaled by; nan where not determined


def _options(*, refine_focal: bool, refine_extra: bool, refine_principal_point: bool):
    pc = _pycolmap()
    options = pc.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_extra_params = refine_extra
    options.refine_principal_point = refine_principal_point
    options.print_summary = False
    options.ceres.solver_options.num_threads = _BA_THREADS
    return options


def _gauge_config(recon):
    """Every registered image, one frame held (the first by name: never depends on ids)."""
    pc = _pycolmap()
    config = pc.BundleAdjustmentConfig()
    ids = sorted(recon.reg_image_ids())
    for image_id in ids:
        config.add_image(image_id)
    anchor = min(ids, key=lambda i: recon.image(i).name)
    config.set_constant_rig_from_world_pose(recon.image(anchor).frame_id)
    return config


def _shared_camera_id(recon, what: str) -> int:
    """The id of the one camera every registered image uses; `what` is done for it alone."""
    used = {recon.image(i).camera_id for i in recon.reg_image_ids()}
    if len(used) != 1:
        raise StageError(f"{what} for one shared camera; this model uses {len(used)}")
    return used.pop()


def principal_point_fit(recon, *, refine_focal: bool, refine_extra: bool) -> PrincipalPointFit:
    """The model's one camera adjusted with its principal point free (see the module docstring)."""
    pc = _pycolmap()
    camera_id = _shared_camera_id(recon, "a principal point is fitted")
    model = pc.Reconstruction(recon)
    before_pp = np.array([model.cameras[camera_id].principal_point_x, model.cameras[camera_id].principal_point_y])
    options = _options(refine_focal=refine_focal, refine_extra=refine_extra, refine_principal_point=True)
    with _native_stderr_to_log():
        pc.create_default_ceres_bundle_adjuster(options, _gauge_config(model), model).solve()
        probe = covariance_copy(model)
        adjuster = pc.create_default_ceres_bundle_adjuster(options, _gauge_config(probe), probe)
        cov_options = pc.BACovarianceOptions()
        cov_options.params = pc.BACovarianceOptionsParams.ALL
        covariance = pc.estimate_ba_covariance(cov_options, probe, adjuster)
    camera = probe.cameras[camera_id]
    block = covariance.get_other_params_cov(camera.params) if covariance is not None else None
    if block is None:  # a singular information matrix: the images do not determine the intrinsics
        moved = np.array([model.cameras[camera_id].principal_point_x, model.cameras[camera_id].principal_point_y])
        shift = moved - before_pp
        return PrincipalPointFit(model, (float(shift[0]), float(shift[1])), (math.inf, math.inf), None, math.nan)
    free = [
        i
        for i in range(len(camera.params))
        if (refine_focal or i not in camera.focal_length_idxs())
        and (refine_extra or i not in camera.extra_params_idxs())
    ]
    count = len(free)
    num_free = 6 * (model.num_reg_images() - 1) - 1 + 3 * model.num_points3D() + count
    scale = _residual_sigma(model, num_free) ** 2
    rows = [free.index(i) for i in camera.principal_point_idxs()]
    point_cov = np.asarray(block, dtype=np.float64)[np.ix_(rows, rows)] * scale
    point_cov = 0.5 * (point_cov + point_cov.T)
    sigma = tuple(float(np.sqrt(max(point_cov[k, k], 0.0))) for k in range(2))
    after_pp = np.array([camera.principal_point_x, camera.principal_point_y])
    shift = after_pp - before_pp
    covariance = tuple(tuple(float(v) for v in row) for row in point_cov)
    return PrincipalPointFit(model, (float(shift[0]), float(shift[1])), sigma, covariance, math.sqrt(scale))


def squared_error_sum(recon) -> float:
    """The sum of the squared reprojection errors (px^2) of every observation: the adjustment's cost."""
    errors = reprojection_errors(recon)
    return float(sum(float(np.sum(e**2)) for e in errors.values()))


def adjusted_at_principal_point(recon, shift_px: tuple[float, float], *, refine_focal: bool, refine_extra: bool):
    """A copy of the model with its one shared camera's principal point moved by shift_px from
    where it is and held there, the rest (poses, points, the intrinsics asked for) re-adjusted."""
    pc = _pycolmap()
    camera_id = _shared_camera_id(recon, "a principal point is placed")
    model = pc.Reconstruction(recon)
    camera = model.cameras[camera_id]
    camera.principal_point_x += float(shift_px[0])
    camera.principal_point_y += float(shift_px[1])
    options = _options(refine_focal=refine_focal, refine_extra=refine_extra, refine_principal_point=False)
    with _native_stderr_to_log():
        pc.create_default_ceres_bundle_adjuster(options, _gauge_config(model), model).solve()
    return model


def with_camera(recon, model: str, params) -> object:
    """A copy of the model whose one shared camera is `model` with `params` (COLMAP's order for
    that model), the poses and points as they are: a known camera (a rendering camera) put in
    to be held while the model is re-adjusted around it."""
    camera_id = _shared_camera_id(recon, "a camera is put in")
    out = _pycolmap().Reconstruction(recon)
    change_camera_model(out, camera_id, model)
    camera = out.cameras[camera_id]
    if len(camera.params) != len(params):
        raise ValueError(f"{model} takes {len(camera.params)} parameters, not {len(params)}")
    camera.params = [float(v) for v in params]
    return out


def squared_errors_by_point(recon) -> dict[int, float]:
    """Per 3D point: the sum of its observations' squared reprojection errors (px^2), the
    adjustment's cost split by track (the observations of one point share its patch's bias)."""
    ids = np.array(sorted(recon.points3D), dtype=np.int64)
    index = {int(i): k for k, i in enumerate(ids)}
    totals = np.zeros(len(ids))
    for image, owners, xy, cam in observations_in_camera(recon):
        if len(xy):
            projected = image.camera.img_from_cam(cam, check_cheirality=False)
            np.add.at(totals, [index[int(i)] for i in owners], np.sum((projected - xy) ** 2, axis=1))
    return {int(i): float(v) for i, v in zip(ids, totals)}


PRINCIPAL_POINT_CHOICES = ("keep", "centre", "free")


def assumption_variant(recon, *, camera_model: str | None = None, principal_point: str = "keep"):
    """A copy of `recon` re-adjusted under another assumption: every camera given `camera_model`
    (its further parameters starting at zero and refined), and its principal point kept where it
    is, moved to the image centre, or refined ("free"). Its focal lengths are refined too."""

    pc = _pycolmap()
    if principal_point not in PRINCIPAL_POINT_CHOICES:
        raise ValueError(f"principal_point {principal_point!r} is not one of {PRINCIPAL_POINT_CHOICES}")
    model = pc.Reconstruction(recon)
    for camera_id, camera in model.cameras.items():
        if camera_model is not None:
            change_camera_model(model, camera_id, camera_model)
            camera = model.cameras[camera_id]
        if principal_point == "centre":
            camera.principal_point_x, camera.principal_point_y = camera.width / 2.0, camera.height / 2.0
    options = _options(
        refine_focal=True, refine_extra=camera_model is not None, refine_principal_point=principal_point == "free"
    )
    with _native_stderr_to_log():
        pc.create_default_ceres_bundle_adjuster(options, _gauge_config(model), model).solve()
    return model
