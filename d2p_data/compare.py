"""Compare recovered camera poses with known ones after a similarity alignment.

Pure numpy, so the demo, the tests and the benchmarks share one definition of "error".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |dst - (s R src + t)|^2 over (N, 3) point sets."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def rotation_angle_deg(R: np.ndarray) -> float:
    cos = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


@dataclass(frozen=True)
class PoseComparison:
    num_images: int
    rotation_error_deg: np.ndarray
    """(N,) angle between recovered and true camera orientation after alignment."""
    position_error: np.ndarray
    """(N,) camera-centre distance after alignment, relative to the true cameras' extent."""
    relative_rotation_error_deg: np.ndarray
    """(M,) for every image pair: angle of R_true_ij^T R_est_ij (independent of the alignment)."""
    names: tuple[str, ...] = ()
    """(N,) the images compared, in the order of the per-image errors."""

    def summary(self) -> dict[str, float]:
        return {
            "images": self.num_images,
            "rotation_median_deg": float(np.median(self.rotation_error_deg)),
            "rotation_max_deg": float(np.max(self.rotation_error_deg)),
            "position_median_rel": float(np.median(self.position_error)),
            "position_max_rel": float(np.max(self.position_error)),
            "relative_rotation_median_deg": float(np.median(self.relative_rotation_error_deg)),
        }


def compare_poses(
    est: dict[str, tuple[np.ndarray, np.ndarray]], true: dict[str, tuple[np.ndarray, np.ndarray]]
) -> PoseComparison:
    """Both dicts: name -> (R_world_from_cam (3,3), camera centre (3,)). Compares common names."""
    names = sorted(set(est) & set(true))
    if len(names) < 3:
        raise ValueError(f"need at least 3 common images to align, have {len(names)}")
    c_est = np.array([est[n][1] for n in names])
    c_true = np.array([true[n][1] for n in names])
    s, R, t = umeyama(c_est, c_true)
    extent = float(np.linalg.norm(c_true - c_true.mean(0), axis=1).max()) or 1.0
    rot_err, pos_err = [], []
    for n, ce, ct in zip(names, c_est, c_true):
        R_aligned = R @ est[n][0]
        rot_err.append(rotation_angle_deg(true[n][0].T @ R_aligned))
        pos_err.append(float(np.linalg.norm(s * R @ ce + t - ct)) / extent)
    rel = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            Ri_e, Rj_e = est[names[i]][0], est[names[j]][0]
            Ri_t, Rj_t = true[names[i]][0], true[names[j]][0]
            rel.append(rotation_angle_deg((Ri_t.T @ Rj_t).T @ (Ri_e.T @ Rj_e)))
    return PoseComparison(len(names), np.array(rot_err), np.array(pos_err), np.array(rel), tuple(names))


def relative_pose_errors(
    est: dict[str, tuple[np.ndarray, np.ndarray]],
    true: dict[str, tuple[np.ndarray, np.ndarray]],
    pairs: list[tuple[str, str]],
) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (name1, name2): the angle (deg) of the relative rotation's error and between the
    two relative translation directions, as D2P scores a pair (cam2 from cam1); both are
    independent of the models' gauge, so no alignment is needed."""

    def relative(poses, a, b):
        (Ra, ca), (Rb, cb) = poses[a], poses[b]  # world_from_cam rotations, centres
        R = Rb.T @ Ra
        t = Rb.T @ (ca - cb)
        return R, t / (np.linalg.norm(t) or 1.0)

    rot, trans = [], []
    for a, b in pairs:
        Re, te = relative(est, a, b)
        Rt, tt = relative(true, a, b)
        rot.append(rotation_angle_deg(Rt.T @ Re))
        trans.append(float(np.degrees(np.arccos(np.clip(te @ tt, -1.0, 1.0)))))
    return np.array(rot), np.array(trans)
