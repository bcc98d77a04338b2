"""Synthetic two-view pairs with exact ground truth, for tests and benchmarks."""

from __future__ import annotations

import numpy as np

from .estimators import PairInput
from .solvers.hypotheses import rodrigues


def synthetic_pair(
    rng: np.random.Generator,
    *,
    n: int = 1000,
    focal: float = 800.0,
    size=(1024, 768),
    noise_px: float = 0.5,
    outliers: float = 0.2,
    depth_scale: float = 1.0,
    depth_shift: tuple[float, float] = (0.0, 0.0),
    depth_noise: float = 0.0,
    baseline: float = 1.0,
) -> PairInput:
    """Points in front of both cameras, seen at `focal` px; the depths handed to the estimator are
    depth_scale * z2 + shift (z1 + shift for image 1), with multiplicative noise, and a fraction
    of the image-2 keypoints replaced by uniform outliers."""
    w, h = size
    K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]])
    R = rodrigues(rng.normal(size=(1, 3)) * 0.15)[0]
    t = rng.normal(size=3)
    t = baseline * t / np.linalg.norm(t)
    kp1 = rng.uniform([0, 0], [w, h], size=(4 * n, 2))
    z1 = rng.uniform(4.0, 10.0, size=4 * n)
    P1 = np.c_[(kp1 - K[:2, 2]) / focal, np.ones(4 * n)] * z1[:, None]
    P2 = P1 @ R.T + t
    kp2 = P2[:, :2] / P2[:, 2:] * focal + K[:2, 2]
    inside = (P2[:, 2] > 0.5) & np.all((kp2 >= 0) & (kp2 < [w, h]), axis=1)
    idx = np.flatnonzero(inside)[:n]
    kp1, kp2, z1, z2 = kp1[idx], kp2[idx], z1[idx], P2[idx, 2]
    kp1 = kp1 + rng.normal(scale=noise_px, size=kp1.shape)
    kp2 = kp2 + rng.normal(scale=noise_px, size=kp2.shape)
    bad = rng.random(len(idx)) < outliers
    kp2[bad] = rng.uniform([0, 0], [w, h], size=(int(bad.sum()), 2))
    d1 = z1 * np.exp(rng.normal(scale=depth_noise, size=z1.shape)) + depth_shift[0]
    d2 = depth_scale * z2 * np.exp(rng.normal(scale=depth_noise, size=z2.shape)) + depth_shift[1]
    return PairInput(kp1, kp2, d1, d2, K, K.copy(), size, size, R, t)
