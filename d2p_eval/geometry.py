"""Relative pose and pose errors, with the conventions of the D2P reference evaluator."""

from __future__ import annotations

import numpy as np


def relative_pose(R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam2_from_cam1 from two world->camera poses (x = R X + t): R = R2 R1^T, t = t2 - R t1."""
    R = R2 @ R1.T
    return R, t2 - R @ t1


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_angle_deg(t_est: np.ndarray, t_gt: np.ndarray, *, fold_sign: bool = False) -> float:
    """Angle between translation directions. Signed by default, as the D2P reference does for
    depth-aware solvers (a flipped t costs 180 deg); fold_sign=True is the IMC/essential-matrix
    convention min(a, 180 - a). 0 when either vector is (near) zero, as in the reference."""
    n_est, n_gt = float(np.linalg.norm(t_est)), float(np.linalg.norm(t_gt))
    if n_est < 1e-6 or n_gt < 1e-6:
        return 0.0
    cos = float(np.dot(t_est, t_gt) / (n_est * n_gt))
    angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return min(angle, 180.0 - angle) if fold_sign else angle


def pose_errors_deg(R_est, t_est, R_gt, t_gt, *, fold_sign: bool = False) -> tuple[float, float, float]:
    """(rotation error, translation angle, pose error = their max); a failed estimate (None
    or not finite) counts as 180 in all three, as in the reference."""
    if R_est is None or t_est is None or not np.all(np.isfinite(R_est)) or not np.all(np.isfinite(t_est)):
        return 180.0, 180.0, 180.0
    r = rotation_error_deg(np.asarray(R_est), np.asarray(R_gt))
    te = translation_angle_deg(np.asarray(t_est), np.asarray(t_gt), fold_sign=fold_sign)
    pose = max(r, te)
    return r, te, pose if np.isfinite(pose) else 180.0


def pose_error_deg(R_est, t_est, R_gt, t_gt, *, fold_sign: bool = False) -> float:
    """max(rotation error, translation angle error); a failed estimate counts as 180."""
    return pose_errors_deg(R_est, t_est, R_gt, t_gt, fold_sign=fold_sign)[2]
