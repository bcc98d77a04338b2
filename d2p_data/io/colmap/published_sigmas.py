"""The published rule for a pair's error bar: the covariance (covariance.py) and two angles
of the scene's record, combined (d2p_data/error_bars.py says why each term)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ...protocol import MAX_SIGMA_DEG
from .covariance import PairSigma, PoseSigmas, relative_pose_sigmas


def _rotation(axis: int, angle_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def tilt_shares(R: np.ndarray, t: np.ndarray, tilt_deg: Sequence[float]) -> tuple[float, float]:
    """(rotation, direction) deg: how far the relative pose (R, unit t; cam2 from cam1) moves when
    every camera turns by the same small tilt in its own frame, tilt_deg[0] about its y axis (a
    principal point off in x) and tilt_deg[1] about its x axis (off in y), the two in quadrature.
    Turned together, R becomes D R D^T and t becomes D t."""
    rotation = direction = 0.0
    for axis, angle in ((1, float(tilt_deg[0])), (0, float(tilt_deg[1]))):
        if angle <= 0:
            continue
        D = _rotation(axis, angle)
        rotation += _angle_deg(D @ R @ D.T @ R.T) ** 2
        direction += float(np.degrees(np.arccos(np.clip((D @ t) @ t, -1.0, 1.0)))) ** 2
    return float(np.sqrt(rotation)), float(np.sqrt(direction))


def published_pair_sigmas(recon, pairs: Sequence[tuple[str, str]], principal_point_tilt_deg: Sequence[float] = (0.0, 0.0),
                          floor_deg: float = 0.0) -> PoseSigmas:
    """The published rule for a pair's error bar (d2p_data/error_bars.py), from the published
    (PINHOLE) model and two angles of the scene's record, in quadrature: the covariance (focal
    lengths unknown, even where sfm held given intrinsics fixed: the bar is then a little wide;
    the principal point known); the principal point's share, its standard deviation as a tilt
    of every camera (tilt_shares); and `floor_deg` for keypoints displaced together in each
    image. The pairs stage writes these, `validate --deep` recomputes them."""
    sigmas = relative_pose_sigmas(recon, pairs, refine_focal=True, refine_extra=False)
    if not pairs or (max(principal_point_tilt_deg) <= 0 and floor_deg <= 0):
        return sigmas
    ids = {recon.image(i).name: i for i in recon.reg_image_ids()}
    out = {}
    for a, b in pairs:
        T1, T2 = recon.image(ids[a]).cam_from_world(), recon.image(ids[b]).cam_from_world()
        R1, R2 = T1.rotation.matrix(), T2.rotation.matrix()
        R = R2 @ R1.T
        t = np.asarray(T2.translation, dtype=np.float64) - R @ np.asarray(T1.translation, dtype=np.float64)
        rot, trans = tilt_shares(R, t / (np.linalg.norm(t) or 1.0), principal_point_tilt_deg)
        own = sigmas.pairs[(a, b)]
        out[(a, b)] = PairSigma(min(float(np.sqrt(own.rotation_deg ** 2 + rot ** 2 + floor_deg ** 2)), MAX_SIGMA_DEG),
                                min(float(np.sqrt(own.translation_deg ** 2 + trans ** 2 + floor_deg ** 2)), MAX_SIGMA_DEG))
    return PoseSigmas(out, sigmas.residual_sigma_px)
