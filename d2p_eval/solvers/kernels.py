"""Compiled loops of the refinement: the robust hybrid cost, the normal equations of its
analytic Jacobian, and Levenberg–Marquardt itself (the R variants' scoring of many models is
solvers.scoring).

Levenberg–Marquardt evaluates one model on every point about ten times per local optimisation
and some ten local optimisations run per pair; in numpy each evaluation is some hundred passes
over the points (one per array operation), so the refinement took most of an estimator's time.
One numba loop per evaluation visits each point once. No fastmath and no parallel loops: the
sums run in point order, so a result does not depend on the machine's threads. The loop around
them (damping, trial steps, the small solve) is compiled too: refine, at the end.

The model is (R, t, s, u, v, q) as in solvers.hypotheses: a point of image 1 is D (d1 + u) X1 with
D = diag(1/q, 1/q, 1) and X = [x, 1]; forward Z1 = R P1 + t is projected into image 2, backward
Z2 = R^T (s D (d2 + v) X2 - t) into image 1, and the Sampson error is that of F = D [t]x R D.
Parameters of a step (apply_step, below): [w (3), t (3), s, (u, v), (q)], R' = exp([w]x) R.
Residual blocks: 0 Sampson (weight w_s), 1 forward, 2 backward (weight lam each).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .hypotheses import Z_MIN as _Z_MIN  # frozen into the compiled code: see hypotheses.Z_MIN

TRUNCATED, CAUCHY, TRUNCATED_CAUCHY = 0, 1, 2
_TINY = np.finfo(np.float64).tiny


@njit(cache=True, inline="always")
def _rho(x, kind, c2):
    if kind == TRUNCATED:
        return min(x, c2)
    if kind == CAUCHY:
        return c2 * np.log1p(x / c2)
    if x <= c2:
        return c2 * np.log1p(x / c2)
    return c2 * np.log(2.0)


@njit(cache=True)
def _points(R, t, s, u, v, q, x1, y1, x2, y2, d1, d2, out):
    """Z1 (out[0:3]) and Z2 (out[3:6]) of one correspondence."""
    a = (d1 + u) / q
    p0, p1, p2 = a * x1, a * y1, d1 + u
    for i in range(3):
        out[i] = R[i, 0] * p0 + R[i, 1] * p1 + R[i, 2] * p2 + t[i]
    b = s * (d2 + v)
    w0, w1, w2 = b * x2 / q - t[0], b * y2 / q - t[1], b - t[2]
    for i in range(3):
        out[3 + i] = R[0, i] * w0 + R[1, i] * w1 + R[2, i] * w2


@njit(cache=True)
def _sampson_parts(F, x1, y1, x2, y2, ab):
    """a = F X1 (ab[0:3]), b = F^T X2 (ab[3:6]); returns x2' F x1 and the Sampson denominator."""
    for i in range(3):
        ab[i] = F[i, 0] * x1 + F[i, 1] * y1 + F[i, 2]
        ab[3 + i] = F[0, i] * x2 + F[1, i] * y2 + F[2, i]
    num = x2 * ab[0] + y2 * ab[1] + ab[2]
    den = max(ab[0] * ab[0] + ab[1] * ab[1] + ab[3] * ab[3] + ab[4] * ab[4], _TINY)
    return num, den


@njit(cache=True)
def hybrid_cost(R, t, s, u, v, q, F, x1, x2, d1, d2, lam, w_s, kind, c2, invalid_cost, sq, valid):
    """Robust cost of one model over all points; fills the squared block norms sq (N, 3) and the
    blocks' validity (N, 3). A block behind the camera costs invalid_cost; with w_s <= 0 the
    Sampson block is absent (cost 0, invalid)."""
    Z = np.empty(6)
    ab = np.empty(6)
    cost = 0.0
    for n in range(x1.shape[0]):
        _points(R, t, s, u, v, q, x1[n, 0], x1[n, 1], x2[n, 0], x2[n, 1], d1[n], d2[n], Z)
        if w_s > 0:
            num, den = _sampson_parts(F, x1[n, 0], x1[n, 1], x2[n, 0], x2[n, 1], ab)
            sq[n, 0] = w_s * num * num / den
            valid[n, 0] = True
            cost += _rho(sq[n, 0], kind, c2)
        else:
            sq[n, 0] = 0.0
            valid[n, 0] = False
        for blk in range(2):
            z = Z[3 * blk + 2]
            target0 = x2[n, 0] if blk == 0 else x1[n, 0]
            target1 = x2[n, 1] if blk == 0 else x1[n, 1]
            ok = z > _Z_MIN
            k = q / (z if ok else 1.0)
            e0 = Z[3 * blk] * k - target0
            e1 = Z[3 * blk + 1] * k - target1
            sq[n, 1 + blk] = lam * (e0 * e0 + e1 * e1)
            valid[n, 1 + blk] = ok
            cost += _rho(sq[n, 1 + blk], kind, c2) if ok else invalid_cost
    return cost


@njit(cache=True)
def _accumulate(H, g, J, r, rows0, rows1, w):
    """H += w J_rows^T J_rows and g += w J_rows^T r_rows, upper triangle of H only."""
    P = H.shape[0]
    for k in range(rows0, rows1):
        for i in range(P):
            wi = w * J[k, i]
            g[i] += wi * r[k]
            for j in range(i, P):
                H[i, j] += wi * J[k, j]


@njit(cache=True)
def normal_equations(R, t, s, u, v, q, F, dF, x1, x2, d1, d2, lam, w_s, weights, col_u, col_v, col_q):
    """J^T W J and J^T W r of the hybrid residuals over the points whose blocks carry weight
    (weights (N, 3)). dF (P, 3, 3) holds the derivatives of F by each parameter. Columns of
    u, v, q are col_u, col_v, col_q (-1 where the parameter is fixed).

    Rows of a reprojection block are pi . dZ with pi = (q / Z_z)(e_x - p_x e_z) (or e_y), so
    pi . (e_k x Y) = e_k . (Y x pi) gives the rotation columns; backward, R'^T = R^T (I - [w]x)
    makes dZ2/dw_k = Z2 x R[k], so the rotation columns are R (pi x Z2)."""
    P = dF.shape[0]
    H = np.zeros((P, P))
    g = np.zeros(P)
    J = np.zeros((5, P))
    r = np.zeros(5)
    Z = np.empty(6)
    ab = np.empty(6)
    sl = np.sqrt(lam)
    sw = np.sqrt(max(w_s, 0.0))
    iq = 1.0 / q
    for n in range(x1.shape[0]):
        w0, w1, w2 = weights[n, 0], weights[n, 1], weights[n, 2]
        if w0 <= 0 and w1 <= 0 and w2 <= 0:
            continue
        X1x, X1y, X2x, X2y = x1[n, 0], x1[n, 1], x2[n, 0], x2[n, 1]
        _points(R, t, s, u, v, q, X1x, X1y, X2x, X2y, d1[n], d2[n], Z)
        if w1 > 0:  # forward, rows 1 and 2
            J[1, :] = 0.0
            J[2, :] = 0.0
            iz = 1.0 / Z[2]
            px, py = Z[0] * iz, Z[1] * iz
            c = q * sl * iz
            r[1] = sl * (q * px - X2x)
            r[2] = sl * (q * py - X2y)
            Y0, Y1, Y2 = Z[0] - t[0], Z[1] - t[1], Z[2] - t[2]
            J[1, 0], J[1, 1], J[1, 2] = -c * px * Y1, c * Y2 + c * px * Y0, -c * Y1
            J[2, 0], J[2, 1], J[2, 2] = -c * py * Y1 - c * Y2, c * py * Y0, c * Y0
            J[1, 3], J[1, 5] = c, -c * px
            J[2, 4], J[2, 5] = c, -c * py
            if col_u >= 0:  # dZ1/du = R D X1
                g0 = R[0, 0] * X1x * iq + R[0, 1] * X1y * iq + R[0, 2]
                g1 = R[1, 0] * X1x * iq + R[1, 1] * X1y * iq + R[1, 2]
                g2 = R[2, 0] * X1x * iq + R[2, 1] * X1y * iq + R[2, 2]
                J[1, col_u] = c * (g0 - px * g2)
                J[2, col_u] = c * (g1 - py * g2)
            if col_q >= 0:  # dZ1/dq = R (dD/dq) (d1 + u) X1, plus the projection's own q
                a = -(d1[n] + u) * iq * iq
                h0, h1, h2 = (
                    R[0, 0] * a * X1x + R[0, 1] * a * X1y,
                    R[1, 0] * a * X1x + R[1, 1] * a * X1y,
                    R[2, 0] * a * X1x + R[2, 1] * a * X1y,
                )
                J[1, col_q] = c * (h0 - px * h2) + sl * px
                J[2, col_q] = c * (h1 - py * h2) + sl * py
            _accumulate(H, g, J, r, 1, 3, w1)
        if w2 > 0:  # backward, rows 3 and 4
            J[3, :] = 0.0
            J[4, :] = 0.0
            Z0, Z1, Z2 = Z[3], Z[4], Z[5]
            iz = 1.0 / Z2
            px, py = Z0 * iz, Z1 * iz
            c = q * sl * iz
            r[3] = sl * (q * px - X1x)
            r[4] = sl * (q * py - X1y)
            cx0, cx1, cx2 = c * px * Z1, -c * px * Z0 - c * Z2, c * Z1  # pi_x x Z2
            cy0, cy1, cy2 = c * Z2 + c * py * Z1, -c * py * Z0, -c * Z0  # pi_y x Z2
            e = d2[n] + v
            Wx, Wy, Wz = e * X2x * iq, e * X2y * iq, e  # W2 = D (d2 + v) X2
            sx, sy = 0.0, 0.0  # R pi . W2 (the s column)
            vx, vy = 0.0, 0.0  # R pi . D X2 (the v column, times s)
            qx, qy = 0.0, 0.0  # R pi . (dD/dq) D^-1 W2 (the q column, times s)
            DX = (X2x * iq, X2y * iq, 1.0)
            dW = (-Wx * iq, -Wy * iq, 0.0)
            for k in range(3):
                J[3, k] = R[k, 0] * cx0 + R[k, 1] * cx1 + R[k, 2] * cx2
                J[4, k] = R[k, 0] * cy0 + R[k, 1] * cy1 + R[k, 2] * cy2
                rpx = c * (R[k, 0] - px * R[k, 2])
                rpy = c * (R[k, 1] - py * R[k, 2])
                J[3, 3 + k], J[4, 3 + k] = -rpx, -rpy
                Wk = Wx if k == 0 else (Wy if k == 1 else Wz)
                sx += rpx * Wk
                sy += rpy * Wk
                vx += rpx * DX[k]
                vy += rpy * DX[k]
                qx += rpx * dW[k]
                qy += rpy * dW[k]
            J[3, 6], J[4, 6] = sx, sy
            if col_v >= 0:
                J[3, col_v], J[4, col_v] = s * vx, s * vy
            if col_q >= 0:
                J[3, col_q], J[4, col_q] = s * qx + sl * px, s * qy + sl * py
            _accumulate(H, g, J, r, 3, 5, w2)
        if w0 > 0 and w_s > 0:  # Sampson, row 0: de/dF_ij = (X2_i X1_j - k (a'_i X1_j + X2_i b'_j)) / sd
            num, den = _sampson_parts(F, X1x, X1y, X2x, X2y, ab)
            sd = np.sqrt(den)
            r[0] = sw * num / sd
            k = num / den
            X1v = (X1x, X1y, 1.0)
            X2v = (X2x, X2y, 1.0)
            for p in range(P):
                acc = 0.0
                for i in range(3):
                    ai = ab[i] if i < 2 else 0.0
                    for j in range(3):
                        bj = ab[3 + j] if j < 2 else 0.0
                        acc += dF[p, i, j] * (X2v[i] * X1v[j] - k * (ai * X1v[j] + X2v[i] * bj))
                J[0, p] = sw * acc / sd
            _accumulate(H, g, J, r, 0, 1, w0)
    for i in range(P):
        for j in range(i):
            H[i, j] = H[j, i]
    return H, g


# ---------------------------------------------------------------- the LM loop
#
# A refinement also takes some forty small steps per call (a trial step, its rotation, F and its
# derivatives, a 7-10 unknown solve, the IRLS weights), each a dozen numpy calls on 3x3 arrays:
# with the few hundred matches of a real pair that interpreter overhead was 85 % of an
# estimator's time. Here one call runs the loop to the end, with the decisions of the Python
# loop it replaced (ransac.refine's docstring): the same damping schedule, the same stopping
# rules. It lives in this file on purpose: numba's cache is invalidated by a change of the file
# that defines the cached function only, and this loop inlines the per-point loops above, so in
# another module an edit of them would leave a stale loop in the cache. col_u, col_v, col_q are
# the step columns of u, v and q (-1 where fixed), P the number of free parameters.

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
def refine(
    R,
    t,
    s,
    u,
    v,
    q,
    x1,
    x2,
    d1,
    d2,
    lam,
    w_s,
    kind,
    c2,
    invalid_cost,
    P,
    col_u,
    col_v,
    col_q,
    max_iterations,
    gradient_tol,
    step_tol,
    cost_tol,
):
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
            new_cost = hybrid_cost(
                R2, t2, s2, u2, v2, q2, F2, x1, x2, d1, d2, lam, w_s, kind, c2, invalid_cost, new_sq, new_valid
            )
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
