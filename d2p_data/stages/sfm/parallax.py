"""Does the camera move enough to give poses? The sfm stage's parallax evidence and rule.

A pose reference needs parallax: rays to the same point from different camera centres.
The rule is on triangulation angles, the quantity parallax *is*. What it must not rest on
is the share of image pairs a homography explains: a plane seen from a moving camera (a
table top under a small object, a façade, a lawn) is explained by a homography as well as a
camera that only turns, yet it has all the parallax a pose needs (the homography of a camera
sliding parallel to a plane, I + t n^T / d with n^T t = 0, has the eigenvalues of a camera
that did not move at all), so that share is recorded as evidence, never used to reject.

Two moments:

- **before matching** (`frame_motion`): a few hundred SIFT features on downscaled frames,
  matched between pairs of frames spread over the video. A camera that never moves (a
  tripod, a CCTV clip) shows in seconds as features that stay where they are in every pair,
  where exhaustive matching and mapping would take minutes before the same verdict. Only a
  displacement far below what the triangulation-angle rule could ever accept rejects here.
- **after mapping** (`model_parallax`): triangulation angles of the model's points and of
  each image's points, the spread of the camera centres relative to the scene's depth, and
  COLMAP's two-view configurations. The model is rejected when the median triangulation
  angle of its points is below the limit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...io import colmap

# Frames are compared at this longest side: plenty for a few hundred features, and the
# displacement limit below is relative to the image size anyway.
_WORK_SIDE = 640
_FEATURES = 400
_MIN_MATCHES = 20
# The early rule rejects only when the camera could not reach the angle limit even with a
# wide lens (focal length half the long side, a 90 deg field of view, wider than a phone's
# main camera) and with this margin on top: never a scene with parallax.
_WIDE_FOCAL_FACTOR = 0.5
_STATIC_MARGIN = 4.0


@dataclass(frozen=True)
class FrameMotion:
    """How far features move between frame pairs spread over the scene."""

    pairs: int
    matched_pairs: int
    max_median_displacement: float  # over the matched pairs, as a fraction of the long side
    static_limit: float  # below this (same unit) on every pair, the camera does not move
    static: bool

    def as_dict(self) -> dict:
        return {
            "pairs": self.pairs,
            "matched_pairs": self.matched_pairs,
            "max_median_displacement": round(self.max_median_displacement, 5),
            "static_limit": round(self.static_limit, 5),
            "static": self.static,
        }

    def reason(self) -> str:
        return (
            f"the camera does not move: over {self.pairs} pairs of frames spread through the video, "
            f"features move at most {self.max_median_displacement:.2%} of the image size (median per pair), "
            f"below the {self.static_limit:.2%} that even the smallest accepted parallax would need; "
            "a pose benchmark needs the camera to move around the scene"
        )


def static_limit(min_triangulation_angle_deg: float) -> float:
    """Median feature displacement (fraction of the long side) below which no pair of frames
    can reach the triangulation-angle limit: a ray turning by angle a moves its image point by
    f tan(a), with a wide lens's f, divided by the margin."""
    return _WIDE_FOCAL_FACTOR * math.tan(math.radians(min_triangulation_angle_deg)) / _STATIC_MARGIN


def sample_pairs(n: int) -> list[tuple[int, int]]:
    """Consecutive frames, and every frame with the one half the scene later (the widest
    baseline a video offers, which an orbit or a walk-around has and a tripod never)."""
    pairs = {(i, i + 1) for i in range(n - 1)}
    half = n // 2
    pairs |= {(i, i + half) for i in range(n - half)} if half > 1 else set()
    return sorted(pairs)


def _features(path: Path):
    import cv2

    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        return None, None, 1
    scale = _WORK_SIDE / max(gray.shape)
    if scale < 1:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=_FEATURES)
    keypoints, descriptors = sift.detectAndCompute(gray, None)
    xy = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
    return xy, descriptors, max(gray.shape)


def _median_displacement(a, b) -> float | None:
    """Median displacement of ratio-test matches between two frames' features, or None when
    they share too few features to say (a new view: that is motion, not stillness)."""
    import cv2

    (xy_a, desc_a, side), (xy_b, desc_b, _) = a, b
    if desc_a is None or desc_b is None or len(xy_a) < _MIN_MATCHES or len(xy_b) < _MIN_MATCHES:
        return None
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc_a, desc_b, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
    if len(good) < _MIN_MATCHES:
        return None
    ia = np.array([m.queryIdx for m in good])
    ib = np.array([m.trainIdx for m in good])
    return float(np.median(np.linalg.norm(xy_a[ia] - xy_b[ib], axis=1))) / side


def frame_motion(paths: Sequence[Path], min_triangulation_angle_deg: float) -> FrameMotion:
    """The early check on the kept frames (in time order)."""
    feats = [_features(p) for p in paths]
    pairs = sample_pairs(len(paths))
    displacements = [d for i, j in pairs if (d := _median_displacement(feats[i], feats[j])) is not None]
    limit = static_limit(min_triangulation_angle_deg)
    largest = max(displacements, default=0.0)
    # Static only when every pair matched and none moved: an unmatched pair is a changed view.
    static = bool(pairs) and len(displacements) == len(pairs) and largest < limit
    return FrameMotion(len(pairs), len(displacements), largest, limit, static)


# The rotation-only fit: at most this many image pairs of the model, each with at most this
# many shared points (spread over the track ids), is plenty to tell a turn from a move.
_ROTATION_PAIRS = 120
_ROTATION_POINTS = 150
_ROTATION_MIN_SHARED = 30
# A camera that only turns: the rotation-only fit explains (90 % of) the pairs within this
# factor of the model's own median observation error. Pure noise alone gives about 2x (both
# images are noisy); parallax gives tens of times (docs/stages.md has the measured ratios).
_ROTATION_MARGIN = 6.0


@dataclass(frozen=True)
class RotationFit:
    """How well one shared camera that only turns (no translation at all) explains the
    model's tracks: per image pair the best rotation between the two images' rays (closed
    form), with the focal length and a one-parameter (division) distortion fitted for the
    whole scene, as a camera turning on a tripod would need."""

    pairs: int
    focal: float
    division: float
    residual_px: float  # 90th percentile over pairs of the pair's median residual
    model_error_px: float  # the model's median observation error on the same pairs
    only_rotates: bool

    def as_dict(self) -> dict:
        return {
            "pairs": self.pairs,
            "focal_px": round(self.focal, 2),
            "division": round(self.division, 4),
            "residual_px_p90": round(self.residual_px, 4),
            "model_error_px": round(self.model_error_px, 4),
            "only_rotates": self.only_rotates,
        }


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P, N, 3) unit rays (zero rows for padding) -> (P, 3, 3) rotations R with b ~ R a."""
    u, _, vt = np.linalg.svd(np.einsum("pni,pnj->pij", a, b))
    v = np.transpose(vt, (0, 2, 1))
    flip = np.sign(np.linalg.det(v @ np.transpose(u, (0, 2, 1))))
    d = np.zeros_like(u)
    d[:, 0, 0] = d[:, 1, 1] = 1
    d[:, 2, 2] = flip
    return v @ d @ np.transpose(u, (0, 2, 1))


def rotation_fit(
    pairs: list[tuple[np.ndarray, np.ndarray]],
    principal_point: np.ndarray,
    half_diagonal: float,
    focal0: float,
    model_error_px: float,
) -> RotationFit:
    """pairs: (N, 2) pixel observations of the same points in two images."""
    count = len(pairs)
    if not count:
        return RotationFit(0, focal0, 0.0, 0.0, model_error_px, False)
    width = max(len(a) for a, _ in pairs)
    xa, xb = np.zeros((count, width, 2)), np.zeros((count, width, 2))
    valid = np.zeros((count, width), bool)
    for k, (a, b) in enumerate(pairs):
        xa[k, : len(a)], xb[k, : len(b)], valid[k, : len(a)] = a - principal_point, b - principal_point, True

    def rays(x: np.ndarray, focal: float, division: float) -> np.ndarray:
        undistorted = x / (1 + division * (x**2).sum(-1, keepdims=True) / half_diagonal**2) / focal
        v = np.concatenate([undistorted, np.ones(undistorted.shape[:-1] + (1,))], -1)
        return v / np.linalg.norm(v, axis=-1, keepdims=True) * valid[..., None]

    def residuals(focal: float, division: float) -> np.ndarray:
        """Per pair, the median distance (undistorted pixels of image b) between b's points
        and a's points turned by the pair's best rotation."""
        a, b = rays(xa, focal, division), rays(xb, focal, division)
        turned = np.einsum("pij,pnj->pni", _kabsch(a, b), a)
        with np.errstate(divide="ignore", invalid="ignore"):
            error = focal * np.linalg.norm(turned[..., :2] / turned[..., 2:] - b[..., :2] / b[..., 2:], axis=-1)
        error = np.where(turned[..., 2] > 0, error, np.inf)  # turned behind the camera: no rotation does it
        return np.nanmedian(np.where(valid, error, np.nan), axis=1)

    low, high = focal0 / 3, focal0 * 3  # focal lengths searched, around the model's
    max_division = 0.4  # at the image corner: stronger than any phone lens

    def score(params: tuple[float, float]) -> float:
        focal, division = params
        if not (low <= focal <= high and abs(division) <= max_division):
            return np.inf
        return float(np.median(residuals(focal, division)))

    # A coarse grid, then a pattern search around the best: deterministic, no optimiser to install.
    grid = [
        (f, k)
        for f in np.exp(np.linspace(np.log(low), np.log(high), 21))
        for k in np.linspace(-max_division, max_division, 9)
    ]
    best = min(grid, key=score)
    best_score, step_f, step_k = score(best), 1.06, 0.05
    for _ in range(60):
        moves = [
            (best[0] * step_f, best[1]),
            (best[0] / step_f, best[1]),
            (best[0], best[1] + step_k),
            (best[0], best[1] - step_k),
        ]
        scored = [(score(m), m) for m in moves]
        top_score, top = min(scored)
        if top_score < best_score:
            best_score, best = top_score, top
        else:
            step_f, step_k = step_f**0.5, step_k / 2
            if step_k < 1e-4:
                break
    residual = float(np.percentile(residuals(*best), 90))
    return RotationFit(
        count, float(best[0]), float(best[1]), residual, model_error_px, residual <= _ROTATION_MARGIN * model_error_px
    )


@dataclass(frozen=True)
class ModelParallax:
    median_angle_deg: float
    quartile_angles_deg: tuple[float, float]
    images_with_parallax: float  # fraction whose own points' median angle reaches the limit
    baseline_to_depth: float  # largest distance between camera centres / median point depth
    two_view_configurations: dict[str, int]
    rotation: RotationFit | None  # None with a camera per image

    def as_dict(self) -> dict:
        return {
            "median_triangulation_angle_deg": round(self.median_angle_deg, 3),
            "triangulation_angle_quartiles_deg": [round(a, 3) for a in self.quartile_angles_deg],
            "images_with_parallax": round(self.images_with_parallax, 4),
            "baseline_to_depth": round(self.baseline_to_depth, 4),
            "two_view_configurations": self.two_view_configurations,
            "rotation_only_fit": self.rotation.as_dict() if self.rotation else None,
        }


def model_parallax(recon, database: Path, min_angle_deg: float, *, shared_camera: bool) -> ModelParallax:
    angles = colmap.triangulation_angles(recon)
    per_image = colmap.image_points(recon)
    medians = [float(np.median(p.parallax)) for p in per_image.values() if p.parallax.size]
    quartiles = (float(np.percentile(angles, 25)), float(np.percentile(angles, 75))) if angles.size else (0.0, 0.0)
    rotation = None
    if shared_camera:
        tracks = colmap.shared_observations(recon, _ROTATION_PAIRS, _ROTATION_POINTS, _ROTATION_MIN_SHARED)
        rotation = rotation_fit(
            tracks.pairs, tracks.principal_point, tracks.half_diagonal, tracks.focal, tracks.median_error
        )
    return ModelParallax(
        median_angle_deg=float(np.median(angles)) if angles.size else 0.0,
        quartile_angles_deg=quartiles,
        images_with_parallax=sum(m >= min_angle_deg for m in medians) / len(medians) if medians else 0.0,
        baseline_to_depth=colmap.baseline_to_depth(recon),
        two_view_configurations=colmap.two_view_configurations(database),
        rotation=rotation,
    )


def rejection(evidence: ModelParallax, min_angle_deg: float) -> str | None:
    """The parallax rule on a mapped model (see the module docstring)."""
    rotation = evidence.rotation
    if rotation is not None and rotation.only_rotates:
        # The model's own angles are then made up: a pan over a plane has a second,
        # translating solution that COLMAP may pick (a synthetic pan came out at 18 deg).
        return (
            f"the camera only turns: one camera rotating in place explains {rotation.pairs} image pairs "
            f"within {rotation.residual_px:.2f} px (the model's own error is {rotation.model_error_px:.2f} px), "
            "so the poses have no parallax to rest on; move the camera around the object, do not only turn it"
        )
    if evidence.median_angle_deg >= min_angle_deg:
        return None
    return (
        f"median triangulation angle {evidence.median_angle_deg:.2f} deg < {min_angle_deg:g} deg "
        f"(camera centres spread over {evidence.baseline_to_depth:.3f} of the scene depth): too little "
        "parallax; move the camera around the object, do not only turn it"
    )
