"""Minimal solvers and estimators of d2p_eval on synthetic geometry with exact ground truth."""

from __future__ import annotations

import sys
import types
from dataclasses import replace

import numpy as np
import pytest

from d2p_eval.estimators import EstimatorSettings, catalogue, gt_consistent, make_estimator
from d2p_eval.geometry import pose_error_deg, rotation_error_deg
from d2p_eval.solvers.hypotheses import rodrigues
from d2p_eval.solvers.minimal import SOLVERS, real_roots
from d2p_eval.synthetic import synthetic_pair

pytest.importorskip("poselib")
FAST = EstimatorSettings(iterations=300)


def _samples(rng, num, k, *, q=1.0, s=0.6, u=0.0, v=0.0):
    R = rodrigues(rng.normal(size=(1, 3)) * 0.3)[0]
    t = rng.normal(size=3)
    P1 = rng.uniform(-1, 1, (num, k, 3)) * [2, 2, 1] + [0, 0, 5]
    P2 = P1 @ R.T + t
    x1, x2 = q * P1[..., :2] / P1[..., 2:], q * P2[..., :2] / P2[..., 2:]
    return (R, t), (x1, x2, P1[..., 2] - u, P2[..., 2] / s - v)


@pytest.mark.parametrize(
    "name,q,u,v", [("h", 1.0, 0.0, 0.0), ("ha", 1.0, 0.8, -1.5), ("hf", 1.7, 0.0, 0.0), ("haf", 1.7, 0.8, -1.5)]
)
def test_minimal_solver_recovers_the_exact_model(name, q, u, v):
    rng = np.random.default_rng(7)
    k, solver = SOLVERS[name]
    (R, t), (x1, x2, d1, d2) = _samples(rng, 200, k, q=q, u=u, v=v)
    models, owner = solver(x1, x2, d1, d2)
    recovered = 0
    for sample in range(200):
        err = [
            np.abs(models.R[j] - R).max()
            + np.abs(models.t[j] - t).max()
            + abs(models.s[j] - 0.6)
            + abs(models.u[j] - u)
            + abs(models.v[j] - v)
            + abs(models.q[j] - q)
            for j in np.flatnonzero(owner == sample)
        ]
        recovered += bool(err) and min(err) < 1e-6
    assert recovered >= 196, f"{name}: exact model among the solutions for {recovered}/200 samples"


def test_real_roots_of_known_polynomials():
    # (x - 1)(x + 2)(x - 3) and x^2 + 1 (no real root)
    c = np.array([[6.0, -5.0, -2.0, 1.0], [1.0, 0.0, 1.0, 0.0]])
    roots = real_roots(c)
    assert sorted(roots[0]) == pytest.approx([-2.0, 1.0, 3.0])
    assert np.isfinite(roots[1]).sum() == 1  # the vanishing leading coefficient's root goes far away
    assert abs(roots[1][np.isfinite(roots[1])][0]) > 1e6


def _error(name, pair, settings=FAST):
    est = make_estimator(name, settings)(pair)
    return pose_error_deg(est.R, est.t, pair.R_gt, pair.t_gt), est


@pytest.mark.parametrize("name", ["B", "H", "H_a", "H_R", "H_a_R"])
def test_calibrated_estimators_are_accurate_with_noise_and_outliers(name):
    rng = np.random.default_rng(11)
    errors = [_error(name, synthetic_pair(rng, n=600, noise_px=0.5, outliers=0.3))[0] for _ in range(3)]
    assert max(errors) < 0.5, errors


def test_h_is_invariant_to_a_global_scale_of_each_depth_map():
    rng = np.random.default_rng(3)
    pair = synthetic_pair(rng, n=500, outliers=0.25)
    scaled = replace(pair, d1=pair.d1 * 7.3, d2=pair.d2 * 0.21)
    _, a = _error("H", pair)
    _, b = _error("H", scaled)
    assert rotation_error_deg(a.R, b.R) < 1e-3
    assert np.degrees(np.arccos(np.clip(a.t @ b.t / np.linalg.norm(a.t) / np.linalg.norm(b.t), -1, 1))) < 1e-3
    assert b.scale == pytest.approx(a.scale * 7.3 / 0.21, rel=1e-4)


def test_h_a_is_invariant_to_scale_and_shift_and_h_is_not():
    rng = np.random.default_rng(4)
    pair = synthetic_pair(rng, n=600, outliers=0.2, noise_px=0.5)
    affine = replace(pair, d1=0.5 * pair.d1 - 1.5, d2=2.0 * pair.d2 + 3.0)  # still positive (z >= 4)
    err_true, _ = _error("H_a", pair)
    err_affine, est = _error("H_a", affine)
    assert err_affine < 0.5 and abs(err_affine - err_true) < 0.2
    assert est.shift1 == pytest.approx(1.5, rel=0.1)  # u = +1.5 undoes the -1.5 shift of d1
    err_h, _ = _error("H_R", affine)
    assert err_h > 2 * max(err_affine, 0.05)  # the test can fail: H with shifted depth is worse


@pytest.mark.parametrize("name", ["B_f", "H_f", "H_af", "H_f_R"])
def test_shared_focal_estimators_recover_the_focal_length(name):
    rng = np.random.default_rng(5)
    focals = []
    for _ in range(3):
        pair = synthetic_pair(rng, n=800, focal=900.0, outliers=0.2, noise_px=0.5, baseline=1.5)
        err, est = _error(name, pair, EstimatorSettings(iterations=500))
        assert err < 2.0, (name, err)
        focals.append(est.focal)
    assert np.median(focals) == pytest.approx(900.0, rel=0.03), focals


def test_r_variants_use_gt_consistent_matches_only():
    rng = np.random.default_rng(6)
    pair = synthetic_pair(rng, n=500, outliers=0.4, noise_px=0.3)
    keep = gt_consistent(pair, 2.0)
    assert 0.5 < keep.mean() < 0.75
    _, est = _error("H_R", pair)
    assert est.num_input == int(keep.sum())


def test_too_few_matches_gives_no_pose_and_180_degrees():
    rng = np.random.default_rng(8)
    pair = synthetic_pair(rng, n=2, outliers=0.0)
    for name in ("B", "H", "H_af"):
        err, est = _error(name, pair)
        assert est.R is None and err == 180.0


def test_poselib_monodepth_backend_is_called_like_the_reference(monkeypatch):
    calls = {}

    class Geometry:
        def __init__(self, R, t):
            self.pose = types.SimpleNamespace(R=R, t=t)
            self.scale, self.shift1, self.shift2 = 2.0, 0.0, 0.0

    def estimate(x1, x2, d1, d2, cam1, cam2, opt, initial_pose=None):
        calls["opt"], calls["cam1"] = opt, cam1
        return Geometry(pair.R_gt, pair.t_gt), {"num_inliers": len(x1)}

    import poselib

    fake = types.ModuleType("poselib")
    fake.__dict__.update({k: getattr(poselib, k) for k in dir(poselib) if not k.startswith("__")})
    fake.estimate_monodepth_relative_pose = estimate
    monkeypatch.setitem(sys.modules, "poselib", fake)
    assert "PL_H_a" in catalogue()
    pair = synthetic_pair(np.random.default_rng(1), n=100)
    err, est = _error("PL_H_a", pair)
    assert err == pytest.approx(0.0, abs=1e-6) and est.scale == 2.0
    opt = calls["opt"]
    assert opt["max_errors"] == [16.0, 2.0]  # reprojection first, as the reference orders them
    assert opt["estimate_shift"] is True and opt["ransac"]["min_iterations"] == opt["ransac"]["max_iterations"]
    assert calls["cam1"]["model"] == "PINHOLE"
