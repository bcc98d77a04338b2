"""The compiled refinement loops (d2p_eval.solvers.kernels) against the numpy residuals of
solvers.hypotheses: the same cost, the same scores, and normal equations whose analytic Jacobian
matches central differences of those residuals, for every free-parameter set."""

from __future__ import annotations

import numpy as np
import pytest

from d2p_eval.solvers import kernels
from d2p_eval.solvers.hypotheses import Hypotheses, PairData, fundamental, reprojection, rodrigues, sampson
from d2p_eval.solvers.ransac import FreeParams, RobustLoss, Thresholds, _scalars, score_models

THR = Thresholds(0.004, 0.03)


def apply_step(model: Hypotheses, delta: np.ndarray, free: FreeParams) -> Hypotheses:
    """Hypotheses (B) from one model and B steps [w (3), t (3), s, (u, v), (q)], each through the
    refinement's own compiled step."""
    rows = [
        kernels.apply_step(model.R[0], model.t[0], *_scalars(model), np.ascontiguousarray(d, float), *free.columns)
        for d in np.atleast_2d(delta)
    ]
    return Hypotheses(*(np.array(column) for column in zip(*rows)))


class _Objective:
    """The compiled cost and normal equations of one pair's points, called as ransac.refine's
    compiled loop calls them."""

    def __init__(self, data: PairData, thr: Thresholds, free: FreeParams, w_sampson: float, loss: RobustLoss):
        self.points = tuple(np.ascontiguousarray(a, float) for a in (data.x1, data.x2, data.d1, data.d2))
        self.lam, self.w_s, self.loss, self.free = thr.lam, max(w_sampson, 0.0), loss, free

    def _epipolar(self, model: Hypotheses, derivatives: bool):
        P = self.free.count if derivatives else 0
        return kernels.epipolar(model.R[0], model.t[0], float(model.q[0]), P, self.free.columns[2])

    def cost(self, model: Hypotheses):
        """Robust cost, squared block norms (N, 3) and their validity (N, 3)."""
        n = len(self.points[0])
        sq, valid = np.empty((n, 3)), np.empty((n, 3), bool)
        F, _ = self._epipolar(model, False)
        cost = kernels.hybrid_cost(
            model.R[0],
            model.t[0],
            *_scalars(model),
            F,
            *self.points,
            self.lam,
            self.w_s,
            self.loss.code,
            self.loss.c2,
            self.loss.invalid_cost,
            sq,
            valid,
        )
        return cost, sq, valid

    def normal_equations(self, model: Hypotheses, weights: np.ndarray):
        """J^T W J and J^T W r, W the IRLS weights (N, 3) of the blocks."""
        F, dF = self._epipolar(model, True)
        return kernels.normal_equations(
            model.R[0],
            model.t[0],
            *_scalars(model),
            F,
            dF,
            *self.points,
            self.lam,
            self.w_s,
            weights,
            *self.free.columns,
        )


def _pair(rng, n=60):
    """Random correspondences (most of them not consistent with any model: the residuals are
    large and varied, which exercises every term) and one model with non-trivial s, u, v, q."""
    data = PairData(
        rng.normal(size=(n, 2)) * 0.4, rng.normal(size=(n, 2)) * 0.4, rng.uniform(3, 6, n), rng.uniform(3, 6, n)
    )
    model = Hypotheses.one(rodrigues(rng.normal(size=(1, 3)) * 0.2)[0], rng.normal(size=3), 1.3, 0.2, -0.1, 1.4)
    return data, model


def _residual_vector(model: Hypotheses, data: PairData, w_s: float) -> np.ndarray:
    """(N, 5) [sqrt(w_s) e_S, sqrt(lam) r_fwd, sqrt(lam) r_bwd] from the numpy residuals."""
    fwd, bwd, _, _ = reprojection(model, data)
    sl = np.sqrt(THR.lam)
    e = np.sqrt(w_s) * sampson(model, data)[0] if w_s > 0 else np.zeros(len(data))
    return np.column_stack([e, sl * fwd[0].T, sl * bwd[0].T])


def _fixed(model: Hypotheses, free: FreeParams) -> Hypotheses:
    """The model with the parameters that `free` does not refine at their neutral values."""
    return Hypotheses(
        model.R,
        model.t,
        model.s,
        model.u if free.shift else np.zeros(1),
        model.v if free.shift else np.zeros(1),
        model.q if free.focal else np.ones(1),
    )


@pytest.mark.parametrize("shift", [False, True])
@pytest.mark.parametrize("focal", [False, True])
@pytest.mark.parametrize("w_s", [1.0, 0.0])
def test_normal_equations_match_central_differences(shift, focal, w_s):
    rng = np.random.default_rng(3)
    data, model = _pair(rng)
    free = FreeParams(shift, focal)
    model = _fixed(model, free)
    loss = RobustLoss("cauchy", THR.sampson)
    objective = _Objective(data, THR, free, w_s, loss)
    _, _, valid = objective.cost(model)
    assert valid[:, 1:].all(), "the test pair should have every point in front of both cameras"
    weights = np.where(valid, rng.uniform(0.2, 1.0, valid.shape), 0.0)
    weights[::7] = 0.0  # points without weight are skipped
    H, g = objective.normal_equations(model, weights)

    P, h = free.count, 1e-6
    J = np.empty((len(data), 5, P))
    for p in range(P):
        step = np.zeros(P)
        step[p] = h
        plus = _residual_vector(apply_step(model, step, free), data, w_s)
        minus = _residual_vector(apply_step(model, -step, free), data, w_s)
        J[..., p] = (plus - minus) / (2 * h)
    r = _residual_vector(model, data, w_s)
    w = weights[:, [0, 1, 1, 2, 2]]
    H_ref = np.einsum("nkp,nk,nkq->pq", J, w, J)
    g_ref = np.einsum("nkp,nk,nk->p", J, w, r)
    scale = np.abs(H_ref).max()
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-6 * np.abs(g_ref).max())
    np.testing.assert_array_equal(H, H.T)


@pytest.mark.parametrize("kind", RobustLoss.KINDS)
def test_hybrid_cost_is_the_robust_sum_of_the_numpy_residuals(kind):
    rng = np.random.default_rng(5)
    data, model = _pair(rng)
    model.t[0, 2] = 4.0  # moves some points behind camera 2: their blocks cost the flat invalid cost
    loss = RobustLoss(kind, THR.sampson)
    cost, sq, valid = _Objective(data, THR, FreeParams(True, True), 1.0, loss).cost(model)
    fwd, bwd, ok1, ok2 = reprojection(model, data)
    assert 0 < (~ok1[0]).sum() + (~ok2[0]).sum() < len(data)
    sq_ref = np.column_stack(
        [sampson(model, data)[0] ** 2, THR.lam * (fwd[0] ** 2).sum(0), THR.lam * (bwd[0] ** 2).sum(0)]
    )
    valid_ref = np.column_stack([np.ones(len(data), bool), ok1[0], ok2[0]])
    np.testing.assert_array_equal(valid, valid_ref)
    np.testing.assert_allclose(sq[valid], sq_ref[valid], rtol=1e-10)
    cost_ref = np.where(valid_ref, loss.rho(sq_ref), loss.invalid_cost).sum()
    assert cost == pytest.approx(cost_ref, rel=1e-12)

    # the R variants have no Sampson block
    cost_r, _, valid_r = _Objective(data, THR, FreeParams(), -1.0, loss).cost(model)
    assert not valid_r[:, 0].any()
    assert cost_r == pytest.approx(
        np.where(valid_ref[:, 1:], loss.rho(sq_ref[:, 1:]), loss.invalid_cost).sum(), rel=1e-12
    )


def test_reprojection_scores_equal_the_numpy_msac_scores():
    rng = np.random.default_rng(9)
    data, _ = _pair(rng, n=200)
    B = 40
    models = Hypotheses(
        rodrigues(rng.normal(size=(B, 3)) * 0.2),
        rng.normal(size=(B, 3)),
        rng.uniform(0.5, 2, B),
        rng.normal(size=B) * 0.1,
        rng.normal(size=B) * 0.1,
        rng.uniform(0.8, 1.5, B),
    )
    models.t[:10, 2] = 4.0  # some points behind camera 1 in the backward direction
    # the first model explains the first half of the points exactly (q = 1, u = v = 0)
    models.q[0], models.u[0], models.v[0] = 1.0, 0.0, 0.0
    X1 = np.c_[data.x1, np.ones(len(data))] * data.d1[:, None]
    X2 = X1 @ models.R[0].T + models.t[0]
    half = slice(0, len(data) // 2)
    data.x2[half] = X2[half, :2] / X2[half, 2:]
    data.d2[half] = X2[half, 2] / models.s[0]
    data = PairData(data.x1, data.x2, data.d1, data.d2)
    scores, counts = score_models(models, data, THR, reprojection_scoring=True)
    fwd, bwd, ok1, ok2 = reprojection(models, data)
    t2 = THR.reproj**2
    e1 = np.where(ok1, (fwd**2).sum(1), np.inf)
    e2 = np.where(ok2, (bwd**2).sum(1), np.inf)
    np.testing.assert_allclose(scores, np.minimum(e1, t2).sum(1) + np.minimum(e2, t2).sum(1), rtol=1e-12)
    np.testing.assert_array_equal(counts, ((e1 < t2) & (e2 < t2)).sum(1))
    assert counts[0] >= len(data) // 2 and (~ok2).any()


def test_compiled_solve_equals_numpy_and_flags_singular_systems():
    rng = np.random.default_rng(11)
    for n in (7, 8, 9, 10):
        J = rng.normal(size=(30, n))
        A = J.T @ J + np.diag(rng.uniform(0, 1, n))
        b = rng.normal(size=n)
        x, ok = kernels._solve(A, b)
        assert ok
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
    singular = np.ones((7, 7))
    assert not kernels._solve(singular, np.ones(7))[1]
    assert not kernels._solve(np.full((7, 7), np.nan), np.ones(7))[1]


def test_compiled_step_is_the_rodrigues_step_of_the_model():
    rng = np.random.default_rng(12)
    _, model = _pair(rng)
    for free in (FreeParams(), FreeParams(True, False), FreeParams(False, True), FreeParams(True, True)):
        delta = rng.normal(size=free.count) * 0.1
        moved = apply_step(model, delta, free)
        np.testing.assert_allclose(moved.R[0], rodrigues(delta[None, :3])[0] @ model.R[0], atol=1e-14)
        np.testing.assert_allclose(moved.t[0], model.t[0] + delta[3:6])
        cu, cv, cq = free.columns
        assert moved.s[0] == model.s[0] + delta[6]
        assert moved.u[0] == (model.u[0] + delta[cu] if cu >= 0 else model.u[0])
        assert moved.v[0] == (model.v[0] + delta[cv] if cv >= 0 else model.v[0])
        assert moved.q[0] == (model.q[0] + delta[cq] if cq >= 0 else model.q[0])
    tiny = apply_step(model, np.r_[1e-14, 0, 0, np.zeros(4)], FreeParams())  # the series branch
    np.testing.assert_allclose(tiny.R[0], model.R[0], atol=1e-13)
    F, _ = kernels.epipolar(model.R[0], model.t[0], float(model.q[0]), 0, -1)
    np.testing.assert_allclose(F, fundamental(model)[0], rtol=1e-12, atol=1e-15)


def _consistent_pair(rng, free: FreeParams, n=80, noise=0.0):
    """Points seen by both cameras of a model (s; u, v with free.shift; q with free.focal; the
    others at rest): x2, d2 follow from x1, d1 exactly, plus Gaussian image noise, so the model
    is the cost's minimum when there is no noise."""
    R = rodrigues(np.array([[0.05, -0.2, 0.03]]))[0]
    t = np.array([0.6, -0.1, 0.2])
    s = 1.3
    u, v = (0.4, -0.3) if free.shift else (0.0, 0.0)
    q = 1.2 if free.focal else 1.0
    x1 = rng.uniform(-0.5, 0.5, (n, 2))
    d1 = rng.uniform(4, 8, n)
    P2 = (np.c_[x1 / q, np.ones(n)] * (d1 + u)[:, None]) @ R.T + t
    x2 = q * P2[:, :2] / P2[:, 2:] + rng.normal(size=(n, 2)) * noise
    return PairData(x1, x2, d1, P2[:, 2] / s - v), Hypotheses.one(R, t, s, u, v, q)


@pytest.mark.parametrize(
    "free", [FreeParams(), FreeParams(True, False), FreeParams(False, True), FreeParams(True, True)]
)
@pytest.mark.parametrize("w_s", [1.0, 0.0])
def test_refinement_returns_to_the_model_that_made_the_points(free, w_s):
    from d2p_eval.solvers.ransac import refine

    rng = np.random.default_rng(13)
    data, truth = _consistent_pair(rng, free)
    start = apply_step(truth, rng.normal(size=free.count) * 0.01, free)
    loss = RobustLoss("cauchy", THR.sampson)
    refined = refine(start, data, THR, free, w_sampson=w_s, loss=loss, max_iterations=100, cost_tol=0.0)
    objective = _Objective(data, THR, free, w_s, loss)
    assert objective.cost(start)[0] > 1e-8
    assert objective.cost(refined)[0] < 1e-16
    np.testing.assert_allclose(refined.R[0], truth.R[0], atol=1e-7)
    np.testing.assert_allclose(refined.t[0], truth.t[0], atol=1e-7)
    np.testing.assert_allclose(
        [refined.s[0], refined.u[0], refined.v[0], refined.q[0]],
        [truth.s[0], truth.u[0], truth.v[0], truth.q[0]],
        atol=1e-6,
    )


def test_refinement_never_raises_the_cost_and_stops_on_an_empty_weight():
    from d2p_eval.solvers.ransac import refine

    rng = np.random.default_rng(14)
    free = FreeParams(True, True)
    data, truth = _consistent_pair(rng, free, noise=0.003)
    start = apply_step(truth, rng.normal(size=free.count) * 0.05, free)
    loss = RobustLoss("truncated", THR.sampson)
    objective = _Objective(data, THR, free, 1.0, loss)
    costs = [
        objective.cost(refine(start, data, THR, free, w_sampson=1.0, loss=loss, max_iterations=k))[0]
        for k in (0, 1, 2, 5, 25)
    ]
    assert costs[0] == objective.cost(start)[0]
    assert all(b <= a for a, b in zip(costs, costs[1:])) and costs[-1] < costs[0]
    far = Hypotheses.one(rodrigues(np.array([[2.5, 0.0, 0.0]]))[0], np.array([30.0, 30.0, 0.0]), 1.0, 0.0, 0.0, 1.0)
    _, sq, valid = objective.cost(far)
    assert not np.where(valid, loss.weight(sq), 0.0).any()  # every block truncated or invalid: no weight
    kept = refine(far, data, THR, free, w_sampson=1.0, loss=loss, max_iterations=25)
    np.testing.assert_array_equal(kept.R, far.R)
    np.testing.assert_array_equal(kept.t, far.t)


@pytest.mark.parametrize("kind", RobustLoss.KINDS)
def test_compiled_irls_weights_are_the_loss_derivative(kind):
    rng = np.random.default_rng(15)
    loss = RobustLoss(kind, 0.5)
    sq = np.r_[rng.uniform(0, 3 * loss.c2, 200), loss.c2, 0.0].reshape(-1, 2)
    sq = np.c_[sq, sq[:, :1]]
    valid = rng.uniform(size=sq.shape) > 0.2
    weights = np.empty_like(sq)
    assert kernels._irls_weights(sq, valid, loss.code, loss.c2, weights)
    np.testing.assert_array_equal(weights, np.where(valid, loss.weight(sq), 0.0))
    assert not kernels._irls_weights(sq, np.zeros_like(valid), loss.code, loss.c2, weights)
    assert not weights.any()
