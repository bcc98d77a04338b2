"""A batch of two-view pose hypotheses (RANSAC models) with depth scale, shifts and focal length, and their
residuals."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A point at or below this depth in a camera's frame is behind it: its reprojection is invalid.
# The compiled loops (solvers.kernels, solvers.scoring) read it too, and numba freezes it into
# their cached code: after changing it, delete those caches (__pycache__/*.nbi, *.nbc).
Z_MIN = 1e-12


@dataclass
class Hypotheses:
    """B pose hypotheses as arrays: R (B,3,3), t (B,3), s, u, v, q (B,)."""

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    u: np.ndarray
    v: np.ndarray
    q: np.ndarray

    def __len__(self) -> int:
        return self.R.shape[0]

    def __getitem__(self, index) -> Hypotheses:
        index = np.atleast_1d(np.arange(len(self))[index])
        return Hypotheses(self.R[index], self.t[index], self.s[index], self.u[index], self.v[index], self.q[index])

    @staticmethod
    def empty() -> Hypotheses:
        z = np.zeros(0)
        return Hypotheses(np.zeros((0, 3, 3)), np.zeros((0, 3)), z, z.copy(), z.copy(), z.copy())

    @staticmethod
    def one(R, t, s=1.0, u=0.0, v=0.0, q=1.0) -> Hypotheses:
        return Hypotheses(
            np.asarray(R, float)[None],
            np.asarray(t, float)[None],
            np.array([s], float),
            np.array([u], float),
            np.array([v], float),
            np.array([q], float),
        )


class PairData:
    """The correspondences of one pair in working coordinates, with their depths, and the
    per-point arrays every residual evaluation needs (computed once, sliced by `subset`)."""

    def __init__(self, x1: np.ndarray, x2: np.ndarray, d1: np.ndarray, d2: np.ndarray, *, _derived=None):
        self.x1, self.x2, self.d1, self.d2 = x1, x2, d1, d2
        if _derived is None:
            X1, X2 = _homogeneous(x1), _homogeneous(x2)
            iu = np.triu_indices(3)
            _derived = {
                "X1": X1,
                "X2": X2,
                "X1d": X1 * d1,
                "X2d": X2 * d2,
                "outer": (X2[:, None, :] * X1[None, :, :]).reshape(9, -1),  # x2_i x1_j
                "quad": np.vstack([X1[iu[0]] * X1[iu[1]], X2[iu[0]] * X2[iu[1]]]),  # (12, N)
            }
        self.derived = _derived

    def __len__(self) -> int:
        return self.x1.shape[0]

    def single(self, key: str) -> np.ndarray:
        """A float32 copy of a derived array, made once."""
        name = key + "32"
        if name not in self.derived:
            self.derived[name] = self.derived[key].astype(np.float32)
        return self.derived[name]

    def subset(self, index) -> PairData:
        return PairData(
            self.x1[index],
            self.x2[index],
            self.d1[index],
            self.d2[index],
            _derived={k: v[:, index] for k, v in self.derived.items() if not k.endswith("32")},
        )


def skew(t: np.ndarray) -> np.ndarray:
    """(B,3) -> (B,3,3) cross-product matrices."""
    S = np.zeros(t.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -t[..., 2], t[..., 1]
    S[..., 1, 0], S[..., 1, 2] = t[..., 2], -t[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -t[..., 1], t[..., 0]
    return S


def rodrigues(w: np.ndarray) -> np.ndarray:
    """(B,3) axis-angle -> (B,3,3) rotation matrices."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-12
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def _apply(M: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(B,3,3) matrices on (3,N) points as one GEMM -> (B,3,N); numpy's batched matmul of small
    matrices loops, one (3B x 3) @ (3 x N) product does not."""
    return (M.reshape(-1, 3) @ pts).reshape(M.shape[0], 3, pts.shape[1])


def _homogeneous(x: np.ndarray) -> np.ndarray:
    return np.vstack([x.T, np.ones(x.shape[0])])


def fundamental(models: Hypotheses) -> np.ndarray:
    """D E D with E = [t]x R and D = diag(1/q, 1/q, 1): the epipolar matrix in working coordinates."""
    E = skew(models.t) @ models.R
    d = np.ones((len(models), 3))
    d[:, 0] = d[:, 1] = 1.0 / models.q
    return d[:, :, None] * E * d[:, None, :]


_IU = np.triu_indices(3)
_SYM = np.where(_IU[0] == _IU[1], 1.0, 2.0)


def _sampson_terms(models: Hypotheses, data: PairData, single: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Numerator x2' F x1 and denominator |(F x1)_12|² + |(F' x2)_12|², each (B, N), as two GEMMs
    against per-point outer products (the denominator is a quadratic form in x1 and in x2).
    single=True computes in float32 (scoring: half the memory traffic, ample precision for
    comparing errors with a threshold)."""
    F = fundamental(models)
    F /= np.max(np.abs(F), axis=(1, 2), keepdims=True)  # the scale of F cancels; keeps float32 in range
    B = len(models)
    i, j = _IU
    c1 = (F[:, 0, i] * F[:, 0, j] + F[:, 1, i] * F[:, 1, j]) * _SYM  # rows 0, 1 of F
    c2 = (F[:, i, 0] * F[:, j, 0] + F[:, i, 1] * F[:, j, 1]) * _SYM  # columns 0, 1
    outer, quad = (
        (data.single("outer"), data.single("quad")) if single else (data.derived["outer"], data.derived["quad"])
    )
    dtype = np.float32 if single else np.float64
    num = F.reshape(B, 9).astype(dtype) @ outer
    den = np.hstack([c1, c2]).astype(dtype) @ quad
    return num, np.maximum(den, np.finfo(dtype).tiny)


def sampson(models: Hypotheses, data: PairData) -> np.ndarray:
    """Signed Sampson error (B, N) in working units of the epipolar matrix D E D: q times the
    Sampson error of E in normalised coordinates, i.e. pixels when q is the focal length."""
    num, den = _sampson_terms(models, data)
    return num / np.sqrt(den)


def sampson_sq(models: Hypotheses, data: PairData, single: bool = False) -> np.ndarray:
    num, den = _sampson_terms(models, data, single)
    num *= num
    num /= den
    return num


def reprojection(models: Hypotheses, data: PairData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Forward and backward reprojection residuals (B, 2, N) in working units, and masks (B, N)
    of the directions whose point lies in front of the camera it is projected into.

    Z1 = R (d1 + u) D x1 + t and Z2 = R' (s (d2 + v) D x2 - t), D = diag(1/q, 1/q, 1), written
    as GEMMs on the fixed point arrays d x and x."""
    q = models.q
    B = len(models)
    D = np.ones((B, 3))
    D[:, 0] = D[:, 1] = 1.0 / q
    X1, X2 = data.derived["X1"], data.derived["X2"]
    RD = models.R * D[:, None, :]
    RtD = np.swapaxes(models.R, 1, 2) * D[:, None, :]
    Z1 = _apply(RD, data.derived["X1d"]) + models.t[:, :, None]
    if np.any(models.u != 0):
        Z1 += models.u[:, None, None] * _apply(RD, X1)
    Rt_t = np.einsum("bji,bj->bi", models.R, models.t)
    Z2 = models.s[:, None, None] * _apply(RtD, data.derived["X2d"]) - Rt_t[:, :, None]
    if np.any(models.v != 0):
        Z2 += (models.s * models.v)[:, None, None] * _apply(RtD, X2)
    ok1 = Z1[:, 2] > Z_MIN
    ok2 = Z2[:, 2] > Z_MIN
    k1 = q[:, None] / np.where(ok1, Z1[:, 2], 1.0)
    k2 = q[:, None] / np.where(ok2, Z2[:, 2], 1.0)
    Z1[:, 0] *= k1
    Z1[:, 0] -= data.x2[:, 0]
    Z1[:, 1] *= k1
    Z1[:, 1] -= data.x2[:, 1]
    Z2[:, 0] *= k2
    Z2[:, 0] -= data.x1[:, 0]
    Z2[:, 1] *= k2
    Z2[:, 1] -= data.x1[:, 1]
    return Z1[:, :2], Z2[:, :2], ok1, ok2
