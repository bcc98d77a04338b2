"""The published rule for a pair's error bar: the covariance (covariance.py) and the
intrinsics' shares (intrinsics.py) combined (d2p_data/error_bars.py says why each term)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ...protocol import MAX_SIGMA_DEG
from .covariance import PairSigma, PoseSigmas, relative_pose_sigmas
from .intrinsics import pose_sensitivity, shift_principal_point


def published_pair_sigmas(recon, pairs: Sequence[tuple[str, str]],
                          principal_point_sigma_px: Sequence[float] = (0.0, 0.0),
                          systematic_px: float = 0.0) -> PoseSigmas:
    """The published rule for a pair's error bar (d2p_data/error_bars.py), from the published
    (PINHOLE) model and two numbers of the scene's record: its focal lengths count as unknowns
    (even where sfm held given intrinsics fixed: the bar is then a little wide); the principal
    point as known to `principal_point_sigma_px` (x, y), each axis's share being the pair's move
    when the point moves by that much (intrinsics.pose_sensitivity); and a floor of
    sqrt(2) x systematic_px / f for keypoints displaced together in each image. The three add
    in quadrature. The pairs stage writes these, `validate --deep` recomputes them."""
    sigmas = relative_pose_sigmas(recon, pairs, refine_focal=True, refine_extra=False)
    sx, sy = (float(v) for v in principal_point_sigma_px)
    shifts = [shift_principal_point(sx, 0.0)] * (sx > 0) + [shift_principal_point(0.0, sy)] * (sy > 0)
    if not pairs or (not shifts and systematic_px <= 0):
        return sigmas
    moved = pose_sensitivity(recon, list(pairs), shifts, refine_focal=True) if shifts else np.zeros((len(pairs), 2))
    focal = {recon.image(i).name: float(recon.image(i).camera.mean_focal_length()) for i in recon.reg_image_ids()}
    out = {}
    for pair, (rot, trans) in zip(pairs, moved):
        own = sigmas.pairs[pair]
        floor = float(np.degrees(np.sqrt(2.0) * systematic_px / (0.5 * (focal[pair[0]] + focal[pair[1]]))))
        out[pair] = PairSigma(min(float(np.sqrt(own.rotation_deg ** 2 + rot ** 2 + floor ** 2)), MAX_SIGMA_DEG),
                              min(float(np.sqrt(own.translation_deg ** 2 + trans ** 2 + floor ** 2)), MAX_SIGMA_DEG))
    return PoseSigmas(out, sigmas.residual_sigma_px)
