"""Symmetric-reprojection MSAC scoring of many models, compiled: the R variants' first scoring.

One loop over the models and, inside it, over the points; it calls no other compiled function,
so numba's cache (invalidated by a change of this file only) never holds a stale copy of one.
No fastmath: sums in point order. The model is (R, t, s, u, v, q) as in solvers.kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .hypotheses import Z_MIN as _Z_MIN  # frozen into the compiled code: see hypotheses.Z_MIN


@njit(cache=True)
def reprojection_scores(R, t, s, u, v, q, x1, x2, d1, d2, t2, scores, counts):
    """MSAC score (truncated at t2 per direction, a point behind a camera costs t2) and the count
    of points inside t2 both ways, for each of B models (arrays of length B).

    Written branch-free over the points, with the model folded into two 3x3 matrices, so the
    compiler vectorises the inner loop: this is the whole cost of an R variant's first scoring."""
    for b in range(R.shape[0]):
        iq = 1.0 / q[b]
        A = R[b].copy()  # forward: Z1 = (d1 + u) A [x1, y1, 1] + t, A = R D
        Bm = R[b].T.copy()  # backward: Z2 = s (d2 + v) B [x2, y2, 1] - R^T t, B = R^T D
        for i in range(3):
            A[i, 0] *= iq
            A[i, 1] *= iq
            Bm[i, 0] *= iq
            Bm[i, 1] *= iq
        tf = t[b]
        tb = np.empty(3)  # R^T t
        for i in range(3):
            tb[i] = R[b, 0, i] * tf[0] + R[b, 1, i] * tf[1] + R[b, 2, i] * tf[2]
        qb, ub, vb, sb = q[b], u[b], v[b], s[b]
        score = 0.0
        count = 0
        for n in range(x1.shape[0]):
            a = d1[n] + ub
            z0 = a * (A[0, 0] * x1[n, 0] + A[0, 1] * x1[n, 1] + A[0, 2]) + tf[0]
            z1 = a * (A[1, 0] * x1[n, 0] + A[1, 1] * x1[n, 1] + A[1, 2]) + tf[1]
            z2 = a * (A[2, 0] * x1[n, 0] + A[2, 1] * x1[n, 1] + A[2, 2]) + tf[2]
            k = qb / z2
            e0, e1 = z0 * k - x2[n, 0], z1 * k - x2[n, 1]
            ef = e0 * e0 + e1 * e1 if z2 > _Z_MIN else np.inf
            c = sb * (d2[n] + vb)
            w0 = c * (Bm[0, 0] * x2[n, 0] + Bm[0, 1] * x2[n, 1] + Bm[0, 2]) - tb[0]
            w1 = c * (Bm[1, 0] * x2[n, 0] + Bm[1, 1] * x2[n, 1] + Bm[1, 2]) - tb[1]
            w2 = c * (Bm[2, 0] * x2[n, 0] + Bm[2, 1] * x2[n, 1] + Bm[2, 2]) - tb[2]
            k = qb / w2
            e0, e1 = w0 * k - x1[n, 0], w1 * k - x1[n, 1]
            eb = e0 * e0 + e1 * e1 if w2 > _Z_MIN else np.inf
            score += min(ef, t2) + min(eb, t2)
            count += (ef < t2) & (eb < t2)
        scores[b] = score
        counts[b] = count
