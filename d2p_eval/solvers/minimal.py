"""Minimal solvers of the RePoseD family, batched over many samples at once.

Each solver takes samples of k correspondences as arrays x1, x2 (S, k, 2) in working
coordinates and depths d1, d2 (S, k), and returns every real, physically valid model (positive
scale, positive shifted depths) as `Hypotheses` plus the index of the sample each came from.

Depths are divided by their sample mean before solving and the solution is mapped back, so
the polynomial coefficients stay well scaled whatever the depth unit.
"""

from __future__ import annotations

import numpy as np

from .hypotheses import Hypotheses

# ---------------------------------------------------------------- polynomials (batched, lowest degree first)


def pmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(a.shape[:-1] + (a.shape[-1] + b.shape[-1] - 1,))
    for i in range(a.shape[-1]):
        out[..., i : i + b.shape[-1]] += a[..., i : i + 1] * b
    return out


def padd(*polys: np.ndarray) -> np.ndarray:
    n = max(p.shape[-1] for p in polys)
    out = np.zeros(polys[0].shape[:-1] + (n,))
    for p in polys:
        out[..., : p.shape[-1]] += p
    return out


def peval(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Evaluate (S, n+1) coefficients at x (S, r) -> (S, r)."""
    out = np.zeros_like(x)
    for k in range(c.shape[-1] - 1, -1, -1):
        out = out * x + c[..., k : k + 1]
    return out


def real_roots(c: np.ndarray, *, imag_tol: float = 1e-8) -> np.ndarray:
    """Real roots of each row of (S, n+1) coefficients (lowest first) -> (S, n), NaN where none.

    Companion-matrix eigenvalues, batched. A vanishing leading coefficient is replaced by a
    tiny one, which moves the missing roots to infinity where the callers' checks drop them."""
    S, n1 = c.shape
    n = n1 - 1
    scale = np.max(np.abs(c), axis=1, keepdims=True)
    ok = np.all(np.isfinite(c), axis=1) & (scale[:, 0] > 0)
    c = np.where(ok[:, None], c / np.where(scale > 0, scale, 1.0), 0.0)
    lead = c[:, -1]
    lead = np.where(np.abs(lead) < 1e-12, np.where(lead < 0, -1e-12, 1e-12), lead)
    comp = np.zeros((S, n, n))
    comp[:, 0, :] = -c[:, n - 1 :: -1] / lead[:, None]
    if n > 1:
        comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    comp[~ok] = 0.0
    ev = np.linalg.eigvals(comp)
    real = np.abs(ev.imag) <= imag_tol * np.maximum(1.0, np.abs(ev.real))
    roots = np.where(real & ok[:, None], ev.real, np.nan)
    return roots


# ---------------------------------------------------------------- geometry helpers


def kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation with Q ≈ R P + t for point sets (B, k, 3)."""
    cp, cq = P.mean(axis=1), Q.mean(axis=1)
    H = np.swapaxes(P - cp[:, None], 1, 2) @ (Q - cq[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    D = np.zeros_like(H)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    t = cq - np.einsum("bij,bj->bi", R, cp)
    return R, t


def lift(x: np.ndarray, d: np.ndarray, q) -> np.ndarray:
    """(B, k, 2) working coordinates and (B, k) depths -> (B, k, 3) points d [x/q, 1]."""
    q = np.asarray(q, float).reshape(-1, 1) if np.ndim(q) else np.full((x.shape[0], 1), float(q))
    return np.stack([x[..., 0] / q, x[..., 1] / q, np.ones_like(d)], axis=-1) * d[..., None]


def _normalised_depths(d1: np.ndarray, d2: np.ndarray):
    a = d1.mean(axis=1)
    b = d2.mean(axis=1)
    return d1 / a[:, None], d2 / b[:, None], a, b


def _models_from_points(x1, x2, d1s, d2s, q, s, u, v, a, b, sample) -> tuple[Hypotheses, np.ndarray]:
    """Align the lifted sample points; map the normalised solution back to the input depth units."""
    P1 = lift(x1, d1s + u[:, None], q)
    P2 = lift(x2, d2s + v[:, None], q) * s[:, None, None]
    R, t = kabsch(P1, P2)
    models = Hypotheses(R, t * a[:, None], s * a / b, u * a, v * b, np.asarray(q, float) * np.ones_like(s))
    return models, sample


def _valid(s, u, v, d1, d2, *extra) -> np.ndarray:
    ok = np.isfinite(s) & (s > 1e-9) & np.all(d1 + u[:, None] > 0, axis=1) & np.all(d2 + v[:, None] > 0, axis=1)
    for e in extra:
        ok &= np.isfinite(e) & (e > 0)
    return ok


# ---------------------------------------------------------------- H: calibrated, scale only (P3P)


def solve_h(x1: np.ndarray, x2: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> tuple[Hypotheses, np.ndarray]:
    """3 points: lift image-1 points with their depths, P3P against image-2 bearings, relative
    scale from the first point's z (the safe component; the reference uses x)."""
    import poselib

    X = lift(x1, d1, 1.0)
    Xb = np.concatenate([x2, np.ones(x2.shape[:2] + (1,))], axis=-1)
    Xb /= np.linalg.norm(Xb, axis=-1, keepdims=True)
    Rs, ts, idx = [], [], []
    for k in range(x1.shape[0]):
        for pose in poselib.p3p(Xb[k], X[k]):
            Rs.append(pose.R)
            ts.append(pose.t)
            idx.append(k)
    if not Rs:
        return Hypotheses.empty(), np.zeros(0, np.int64)
    R, t, idx = np.array(Rs), np.array(ts), np.array(idx)
    z = np.einsum("bj,bj->b", R[:, 2], X[idx, 0]) + t[:, 2]
    s = z / d2[idx, 0]
    ok = np.isfinite(s) & (s > 0)
    n = int(ok.sum())
    return Hypotheses(R[ok], t[ok], s[ok], np.zeros(n), np.zeros(n), np.ones(n)), idx[ok]


# ---------------------------------------------------------------- H_a: calibrated, scale + shifts (3PT_suv)

_PAIRS3 = ((0, 1), (0, 2), (1, 2))


def solve_ha(x1, x2, d1, d2) -> tuple[Hypotheses, np.ndarray]:
    """3 points, unknowns s, u, v: distance preservation gives [s²v², s²v, s²] = G [u², u, 1]; the
    consistency (s²v)² = s²v² · s² is a quartic in u."""
    d1s, d2s, a, b = _normalised_depths(d1, d2)
    X1 = np.concatenate([x1, np.ones(x1.shape[:2] + (1,))], axis=-1)
    X2 = np.concatenate([x2, np.ones(x2.shape[:2] + (1,))], axis=-1)
    M = np.zeros((x1.shape[0], 3, 3))
    N = np.zeros_like(M)
    for r, (i, j) in enumerate(_PAIRS3):
        dy = X2[:, i] - X2[:, j]
        p = d2s[:, i, None] * X2[:, i] - d2s[:, j, None] * X2[:, j]
        dx = X1[:, i] - X1[:, j]
        qv = d1s[:, i, None] * X1[:, i] - d1s[:, j, None] * X1[:, j]
        M[:, r] = np.stack([np.sum(dy * dy, -1), 2 * np.sum(p * dy, -1), np.sum(p * p, -1)], -1)
        N[:, r] = np.stack([np.sum(dx * dx, -1), 2 * np.sum(qv * dx, -1), np.sum(qv * qv, -1)], -1)
    good = np.abs(np.linalg.det(M)) > 1e-14
    M[~good] = np.eye(3)
    G = np.linalg.solve(M, N)  # rows: coefficients of u², u, 1
    g = G[:, :, ::-1]  # lowest first
    quartic = padd(pmul(g[:, 1], g[:, 1]), -pmul(g[:, 0], g[:, 2]))
    u = real_roots(quartic)  # (S, 4)
    s2 = peval(g[:, 2], u)
    sv = peval(g[:, 1], u)
    sample = np.repeat(np.arange(x1.shape[0]), 4)
    u, s2, sv = u.ravel(), s2.ravel(), sv.ravel()
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.sqrt(s2)
        v = sv / s2
    ok = good[sample] & _valid(s, u, v, d1s[sample], d2s[sample])
    sample = sample[ok]
    return _models_from_points(
        x1[sample], x2[sample], d1s[sample], d2s[sample], 1.0, s[ok], u[ok], v[ok], a[sample], b[sample], sample
    )


# ---------------------------------------------------------------- H_f: shared focal, scale only (3PT_s00f)


def solve_hf(x1, x2, d1, d2) -> tuple[Hypotheses, np.ndarray]:
    """3 points, unknowns f and s; the third depth of image 2 is dropped and solved for (δ) to make
    the problem minimal. With F = f², each squared distance times F is affine in F:
    A_ij = F (d1_i - d1_j)² + |d1_i x1_i - d1_j x1_j|², and A_ij = s² B_ij. Subtracting the two
    equations that hold δ leaves one linear in δ; substituting δ(F) gives a quintic in F."""
    d1s, d2s, a, b = _normalised_depths(d1, d2)

    def affine(d, x, i, j):  # F (d_i - d_j)² + |d_i x_i - d_j x_j|² as [const, F] coefficients
        w = d[:, i, None] * x[:, i] - d[:, j, None] * x[:, j]
        return np.stack([np.sum(w * w, -1), (d[:, i] - d[:, j]) ** 2], -1)

    A12, A13, A23 = affine(d1s, x1, 0, 1), affine(d1s, x1, 0, 2), affine(d1s, x1, 1, 2)
    B12 = affine(d2s, x2, 0, 1)
    e1, e2 = d2s[:, 0], d2s[:, 1]
    p = np.sum(x2 * x2, -1)  # |x2_k|²
    q13 = np.sum(x2[:, 0] * x2[:, 2], -1)
    q23 = np.sum(x2[:, 1] * x2[:, 2], -1)
    one = np.ones_like(e1)
    Fp1, Fp3, Fq13 = np.stack([p[:, 0], one], -1), np.stack([p[:, 2], one], -1), np.stack([q13, one], -1)
    C = np.stack([e1**2 * p[:, 0] - e2**2 * p[:, 1], e1**2 - e2**2], -1)
    L = np.stack([e1 * q13 - e2 * q23, e1 - e2], -1)
    Nd = padd(pmul(A12, C), -pmul(padd(A13, -A23), B12))
    Dd = 2.0 * pmul(A12, L)
    inner = padd((e1**2)[:, None] * pmul(A12, Fp1), -pmul(A13, B12))
    poly = padd(
        pmul(Fp3, pmul(Nd, Nd)),
        -4.0 * e1[:, None] * pmul(pmul(A12, Fq13), pmul(L, Nd)),
        4.0 * pmul(pmul(A12, pmul(L, L)), inner),
    )
    F = real_roots(poly)  # (S, 5)
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = peval(Nd, F) / peval(Dd, F)
        s2 = peval(A12, F) / peval(B12, F)
        s = np.sqrt(s2)
        f = np.sqrt(F)
    sample = np.repeat(np.arange(x1.shape[0]), F.shape[1])
    f, s, delta = f.ravel(), s.ravel(), delta.ravel()
    d2full = d2s[sample].copy()
    d2full[:, 2] = delta
    zeros = np.zeros_like(s)
    ok = _valid(s, zeros, zeros, d1s[sample], np.where(np.isfinite(d2full), d2full, -1.0), f)
    sample = sample[ok]
    return _models_from_points(
        x1[sample],
        x2[sample],
        d1s[sample],
        d2full[ok],
        f[ok],
        s[ok],
        zeros[ok],
        zeros[ok],
        a[sample],
        b[sample],
        sample,
    )


# ---------------------------------------------------------------- H_a,f: shared focal, scale + shifts (4 points)

_PAIRS4 = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def solve_haf(x1, x2, d1, d2) -> tuple[Hypotheses, np.ndarray]:
    """4 points, unknowns s, u, v, f. Each of the 6 pairwise distances gives one equation linear in
    the monomials m = [F, u², u, s²F, s²v², s²v, s², 1]; their 2-dimensional null space with
    m[7] = 1 is a line, and u² = u·u picks at most two points on it (a simpler route than the
    paper's elimination template; it uses all six distances of the sample)."""
    d1s, d2s, a, b = _normalised_depths(d1, d2)
    rows = []
    for i, j in _PAIRS4:
        dx1, dx2 = x1[:, i] - x1[:, j], x2[:, i] - x2[:, j]
        D1 = d1s[:, i, None] * x1[:, i] - d1s[:, j, None] * x1[:, j]
        D2 = d2s[:, i, None] * x2[:, i] - d2s[:, j, None] * x2[:, j]
        rows.append(
            np.stack(
                [
                    (d1s[:, i] - d1s[:, j]) ** 2,
                    np.sum(dx1 * dx1, -1),
                    2 * np.sum(D1 * dx1, -1),
                    -((d2s[:, i] - d2s[:, j]) ** 2),
                    -np.sum(dx2 * dx2, -1),
                    -2 * np.sum(D2 * dx2, -1),
                    -np.sum(D2 * D2, -1),
                    np.sum(D1 * D1, -1),
                ],
                -1,
            )
        )
    A = np.stack(rows, 1)  # (S, 6, 8)
    _, _, Vt = np.linalg.svd(A)
    n1, n2 = Vt[:, -2], Vt[:, -1]
    w, z = n1[:, 7:8], n2[:, 7:8]
    norm = w**2 + z**2
    m0 = (w * n1 + z * n2) / np.where(norm > 0, norm, 1.0)
    dv = z * n1 - w * n2
    # (m0_1 + λ dv_1) = (m0_2 + λ dv_2)²
    quad = np.stack([m0[:, 2] ** 2 - m0[:, 1], 2 * m0[:, 2] * dv[:, 2] - dv[:, 1], dv[:, 2] ** 2], -1)
    lam = real_roots(quad)  # (S, 2)
    m = m0[:, None, :] + lam[..., None] * dv[:, None, :]  # (S, 2, 8)
    sample = np.repeat(np.arange(x1.shape[0]), 2)
    m = m.reshape(-1, 8)
    with np.errstate(invalid="ignore", divide="ignore"):
        F, u, S2 = m[:, 0], m[:, 2], m[:, 6]
        s = np.sqrt(S2)
        v = m[:, 5] / S2
        f = np.sqrt(F)
    ok = (norm[sample, 0] > 1e-20) & _valid(s, u, v, d1s[sample], d2s[sample], f)
    sample = sample[ok]
    return _models_from_points(
        x1[sample], x2[sample], d1s[sample], d2s[sample], f[ok], s[ok], u[ok], v[ok], a[sample], b[sample], sample
    )


SOLVERS = {"h": (3, solve_h), "ha": (3, solve_ha), "hf": (3, solve_hf), "haf": (4, solve_haf)}
