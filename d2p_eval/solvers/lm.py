"""Levenberg–Marquardt on the robust hybrid cost, the whole loop compiled.

The per-point passes (solvers.kernels) were compiled first, but a refinement also takes some
forty small steps per call (a trial step, its rotation, F and its derivatives, a 7-10 unknown
solve, the IRLS weights), each a dozen numpy calls on 3x3 arrays: with the few hundred matches
of a real pair that interpreter overhead was 85 % of an estimator's time. Here one call runs the
loop to the end. The decisions are those of the loop it replaces (ransac.refine's docstring):
the same damping schedule, the same stopping rules, the same arithmetic in the same order; no
fastmath and no threads, so a result does not depend on the machine.

Step parameters [w (3), t (3), s, (u, v), (q)] as kernels' docstring; col_u, col_v, col_q are
the columns of u, v and q (-1 where fixed) and P the number of free parameters.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernels import CAUCHY, TRUNCATED, hybrid_cost, normal_equations

DAMPING_START, DAMPING_MIN, DAMPING_MAX = 1e-3, 1e-10, 1e10


@njit(cache=True)
def _cross_matrix(a, out):
    out[0, 0], out[0, 1], out[0, 2] = 0.0, -a[2], a[1]
    out[1, 0], out[1, 1], out[1, 2] = a[2], 0.0, -a[0]
    out[2, 0], out[2, 1], out[2, 2] = -a[1], a[0], 0.0


@njit(cache=True)
def _matmul3(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True)
def rotation_step(w, R):
    """exp([w]x) R (Rodrigues; the first-order series below 1e-12 rad, as hypotheses.rodrigues)."""
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if theta < 1e-12:
        a, b = 1.0, 0.5
    else:
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta**2
    K = np.empty((3, 3))
    _cross_matrix(w, K)
    KK = np.empty((3, 3))
    _matmul3(K, K, KK)
    E = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            E[i, j] = (1.0 if i == j else 0.0) + a * K[i, j] + b * KK[i, j]
    out = np.empty((3, 3))
    _matmul3(E, R, out)
    return out


@njit(cache=True)
def epipolar(R, t, q, P, col_q):
    """F = D [t]x R D (D = diag(1/q, 1/q, 1)) and dF (P, 3, 3), its derivative by each step
    parameter: R' = exp([w]x) R gives dE/dw_k = [t]x [e_k]x R, dE/dt_k = [e_k]x R; s, u, v: none;
    q (col_q >= 0) through D. P = 0 gives F only."""
    T = np.empty((3, 3))
    _cross_matrix(t, T)
    E = np.empty((3, 3))
    _matmul3(T, R, E)
    D = (1.0 / q, 1.0 / q, 1.0)
    F = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            F[i, j] = D[i] * E[i, j] * D[j]
    dF = np.zeros((P, 3, 3))
    if P == 0:
        return F, dF
    G = np.empty((3, 3))
    GR = np.empty((3, 3))
    TGR = np.empty((3, 3))
    e = np.zeros(3)
    for k in range(3):
        e[:] = 0.0
        e[k] = 1.0
        _cross_matrix(e, G)
        _matmul3(G, R, GR)
        _matmul3(T, GR, TGR)
        for i in range(3):
            for j in range(3):
                dF[k, i, j] = D[i] * TGR[i, j] * D[j]
                dF[3 + k, i, j] = D[i] * GR[i, j] * D[j]
    if col_q >= 0:
        dD = (-1.0 / q**2, -1.0 / q**2, 0.0)
        for i in range(3):
            for j in range(3):
                dF[col_q, i, j] = dD[i] * E[i, j] * D[j] + D[i] * E[i, j] * dD[j]
    return F, dF


@njit(cache=True)
def _solve(A, b):
    """x with A x = b by Gaussian elimination with partial pivoting; ok False when a pivot is
    exactly zero (LAPACK's singular matrix) or not finite."""
    n = A.shape[0]
    M = A.copy()
    x = b.copy()
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[p, c]):
                p = r
        if M[p, c] == 0.0 or not np.isfinite(M[p, c]):
            return x, False
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            x[c], x[p] = x[p], x[c]
        for r in range(c + 1, n):
            f = M[r, c] / M[c, c]
            if f != 0.0:
                for j in range(c, n):
                    M[r, j] -= f * M[c, j]
                x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        acc = x[c]
        for j in range(c + 1, n):
            acc -= M[c, j] * x[j]
        x[c] = acc / M[c, c]
    return x, True


@njit(cache=True)
def _irls_weights(sq, valid, kind, c2, out):
    """The robust loss's derivative at each block's squared norm (ransac.RobustLoss.weight), 0
    for invalid blocks; returns whether any block carries weight."""
    any_weight = False
    for n in range(sq.shape[0]):
        for k in range(3):
            x = sq[n, k]
            if not valid[n, k]:
                w = 0.0
            elif kind == TRUNCATED:
                w = 1.0 if x < c2 else 0.0
            elif kind == CAUCHY or x <= c2:
                w = 1.0 / (1.0 + x / c2)
            else:
                w = 0.0
            out[n, k] = w
            any_weight = any_weight or w != 0.0
    return any_weight


@njit(cache=True)
def apply_step(R, t, s, u, v, q, delta, col_u, col_v, col_q):
    """The model moved by one step [w (3), t (3), s, (u, v), (q)]."""
    R2 = rotation_step(delta[:3], R)
    t2 = t + delta[3:6]
    s2 = s + delta[6]
    u2 = u + delta[col_u] if col_u >= 0 else u
    v2 = v + delta[col_v] if col_v >= 0 else v
    q2 = q + delta[col_q] if col_q >= 0 else q
    return R2, t2, s2, u2, v2, q2


@njit(cache=True)
def refine(R, t, s, u, v, q, x1, x2, d1, d2, lam, w_s, kind, c2, invalid_cost, P, col_u, col_v, col_q,
           max_iterations, gradient_tol, step_tol, cost_tol):
    """The refined model (R, t, s, u, v, q). w_s >= 0 (0: no Sampson block)."""
    n = x1.shape[0]
    sq, valid = np.empty((n, 3)), np.empty((n, 3), np.bool_)
    new_sq, new_valid = np.empty((n, 3)), np.empty((n, 3), np.bool_)
    weights = np.empty((n, 3))
    F, _ = epipolar(R, t, q, 0, -1)
    cost = hybrid_cost(R, t, s, u, v, q, F, x1, x2, d1, d2, lam, w_s, kind, c2, invalid_cost, sq, valid)
    damping = DAMPING_START
    for _ in range(max_iterations):
        if not _irls_weights(sq, valid, kind, c2, weights):
            break
        F, dF = epipolar(R, t, q, P, col_q)
        H, g = normal_equations(R, t, s, u, v, q, F, dF, x1, x2, d1, d2, lam, w_s, weights, col_u, col_v, col_q)
        if np.max(np.abs(g)) < gradient_tol:
            break
        improved = converged = False
        step_norm = 0.0
        while damping < DAMPING_MAX:
            A = H.copy()
            for i in range(P):
                A[i, i] = H[i, i] + damping * (H[i, i] + 1e-12)
            delta, ok = _solve(A, g)
            if not ok:
                damping *= 10
                continue
            delta = -delta
            step_norm = np.sqrt(np.sum(delta * delta))
            R2, t2, s2, u2, v2, q2 = apply_step(R, t, s, u, v, q, delta, col_u, col_v, col_q)
            F2, _ = epipolar(R2, t2, q2, 0, -1)
            new_cost = hybrid_cost(R2, t2, s2, u2, v2, q2, F2, x1, x2, d1, d2, lam, w_s, kind, c2, invalid_cost,
                                   new_sq, new_valid)
            if new_cost < cost:
                converged = cost - new_cost < cost_tol * cost
                R, t, s, u, v, q, cost = R2, t2, s2, u2, v2, q2, new_cost
                sq, new_sq = new_sq, sq
                valid, new_valid = new_valid, valid
                damping = max(damping / 10, DAMPING_MIN)
                improved = True
                break
            damping *= 10
        if not improved or converged or step_norm < step_tol:
            break
    return R, t, s, u, v, q
