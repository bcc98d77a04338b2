"""LO-RANSAC with the control flow of PoseLib's `ransac()`, batched where the order allows.

Every minimal sample of every iteration is drawn, solved and scored at once (scoring the minimal
models does not depend on what local optimisation found), then the iterations are replayed in
order to decide which model is locally optimised and which becomes the best — the same
decisions the sequential loop makes. Local optimisation (LO) and the final refinement are
Levenberg–Marquardt over the hybrid cost of solvers.md §2.6–2.7.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import kernels, scoring
from .hypotheses import Hypotheses, PairData, reprojection, sampson_sq

# LM stops when a step lowers the cost by less than this fraction: later steps move the pose by
# far less than the noise (benchmarks/eval.py prints the errors to check a change of it).
COST_TOL = 1e-6
SCORE_CHUNK = 64  # models scored per batch: small enough that the (64, N) temporaries stay in cache


@dataclass(frozen=True)
class Thresholds:
    """Thresholds in working units (pixels scaled by the working coordinates' unit)."""

    sampson: float
    reproj: float

    @property
    def lam(self) -> float:
        """Weight of the reprojection blocks: truncating sqrt(lam) r at `sampson` truncates r at `reproj`."""
        return (self.sampson / self.reproj) ** 2


@dataclass(frozen=True)
class RansacConfig:
    iterations: int = 1000
    weight_sampson: float = 1.0  # <= 0: R-variant (symmetric reprojection scoring and refinement)
    lo_iterations: int = 25
    final_iterations: int = 100
    final_loss: str = "cauchy"  # or "truncated_cauchy"
    seed: int = 0


@dataclass
class RansacInfo:
    iterations: int = 0
    refinements: int = 0
    num_inliers: int = 0
    score: float = float("inf")
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


@dataclass(frozen=True)
class FreeParams:
    shift: bool = False
    focal: bool = False

    @property
    def count(self) -> int:
        return 7 + 2 * self.shift + self.focal

    @property
    def columns(self) -> tuple[int, int, int]:
        """Step columns of u, v and q ([w (3), t (3), s, (u, v), (q)]), -1 where fixed."""
        u, v = (7, 8) if self.shift else (-1, -1)
        return u, v, self.count - 1 if self.focal else -1


# ---------------------------------------------------------------- scoring


def score_models(models: Hypotheses, data: PairData, thr: Thresholds, reprojection_scoring: bool):
    """MSAC score and inlier count of each model: Sampson (hybrid) or symmetric reprojection (R)."""
    scores = np.empty(len(models))
    counts = np.empty(len(models), np.int64)
    if reprojection_scoring:
        scoring.reprojection_scores(
            models.R,
            models.t,
            models.s,
            models.u,
            models.v,
            models.q,
            data.x1,
            data.x2,
            data.d1,
            data.d2,
            thr.reproj**2,
            scores,
            counts,
        )
        return scores, counts
    t2 = np.float32(thr.sampson**2)
    for start in range(0, len(models), SCORE_CHUNK):
        chunk = models[start : start + SCORE_CHUNK]
        sq = sampson_sq(chunk, data, single=True)
        scores[start : start + len(chunk)] = np.minimum(sq, t2).sum(1, dtype=np.float64)
        counts[start : start + len(chunk)] = (sq < t2).sum(1)
    return scores, counts


def inlier_mask(model: Hypotheses, data: PairData, thr: Thresholds, reprojection_scoring: bool) -> np.ndarray:
    if not reprojection_scoring:
        return sampson_sq(model, data)[0] < thr.sampson**2
    fwd, bwd, ok1, ok2 = reprojection(model, data)
    t2 = thr.reproj**2
    return ok1[0] & ok2[0] & (fwd[0, 0] ** 2 + fwd[0, 1] ** 2 < t2) & (bwd[0, 0] ** 2 + bwd[0, 1] ** 2 < t2)


# ---------------------------------------------------------------- robust least squares


class RobustLoss:
    """rho(x) of a squared block norm x, and its derivative (the IRLS weight)."""

    KINDS = ("truncated", "cauchy", "truncated_cauchy")  # the order of kernels.TRUNCATED, ...

    def __init__(self, kind: str, c: float):
        if kind not in self.KINDS:
            raise ValueError(f"unknown loss {kind!r}")
        self.kind, self.c2 = kind, c * c
        self.code = self.KINDS.index(kind)

    def rho(self, x: np.ndarray) -> np.ndarray:
        if self.kind == "truncated":
            return np.minimum(x, self.c2)
        if self.kind == "cauchy":
            return self.c2 * np.log1p(x / self.c2)
        return np.where(x <= self.c2, self.c2 * np.log1p(np.minimum(x, self.c2) / self.c2), self.c2 * np.log(2.0))

    def weight(self, x: np.ndarray) -> np.ndarray:
        if self.kind == "truncated":
            return (x < self.c2).astype(float)
        if self.kind == "cauchy":
            return 1.0 / (1.0 + x / self.c2)
        return np.where(x <= self.c2, 1.0 / (1.0 + x / self.c2), 0.0)

    @property
    def invalid_cost(self) -> float:
        """What a block behind the camera costs: the loss at 100 times the scale, flat."""
        return float(self.rho(np.array(100.0 * self.c2)))


def _scalars(model: Hypotheses) -> tuple[float, float, float, float]:
    return float(model.s[0]), float(model.u[0]), float(model.v[0]), float(model.q[0])


def refine(
    model: Hypotheses,
    data: PairData,
    thr: Thresholds,
    free: FreeParams,
    *,
    w_sampson: float,
    loss: RobustLoss,
    max_iterations: int,
    gradient_tol: float = 1e-10,
    step_tol: float = 1e-8,
    cost_tol: float | None = None,
) -> Hypotheses:
    """Levenberg–Marquardt on the robust hybrid cost (IRLS weights per residual block).

    The Jacobian is analytic. Each iteration weighs the blocks by the loss's derivative at the
    current residuals, solves the damped normal equations (damping from 1e-3, x10 after a step
    that does not lower the cost, /10 after one that does) and stops when a step lowers the cost
    by less than cost_tol of it, moves by less than step_tol, the gradient falls below
    gradient_tol, no block carries weight, or no damping below 1e10 lowers the cost. The whole
    loop is one compiled call (solvers.kernels.refine)."""
    if len(data) == 0:
        return model

    cost_tol = COST_TOL if cost_tol is None else cost_tol
    points = (np.ascontiguousarray(a, float) for a in (data.x1, data.x2, data.d1, data.d2))
    R, t, s, u, v, q = kernels.refine(
        np.ascontiguousarray(model.R[0], float),
        np.ascontiguousarray(model.t[0], float),
        *_scalars(model),
        *points,
        thr.lam,
        max(w_sampson, 0.0),
        loss.code,
        loss.c2,
        loss.invalid_cost,
        free.count,
        *free.columns,
        max_iterations,
        gradient_tol,
        step_tol,
        cost_tol,
    )
    return Hypotheses.one(R, t, s, u, v, q)


# ---------------------------------------------------------------- the loop


def draw_samples(n: int, k: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """(iterations, k) indices, distinct within a row, uniform."""
    samples = rng.integers(0, n, size=(iterations, k))
    while True:
        srt = np.sort(samples, axis=1)
        dup = np.any(srt[:, 1:] == srt[:, :-1], axis=1)
        if not dup.any():
            return samples
        samples[dup] = rng.integers(0, n, size=(int(dup.sum()), k))


def lo_ransac(data: PairData, solver, k: int, thr: Thresholds, free: FreeParams, cfg: RansacConfig):
    """Best model (a Hypotheses of length 1, or None) and RansacInfo."""
    info = RansacInfo(iterations=cfg.iterations)
    n = len(data)
    if n < k:
        info.inliers = np.zeros(n, bool)
        return None, info
    r_scoring = cfg.weight_sampson <= 0
    rng = np.random.default_rng(cfg.seed)
    samples = draw_samples(n, k, cfg.iterations, rng)
    models, owner = solver(data.x1[samples], data.x2[samples], data.d1[samples], data.d2[samples])
    if len(models) == 0:
        info.inliers = np.zeros(n, bool)
        return None, info
    scores, counts = score_models(models, data, thr, r_scoring)
    lo_loss = RobustLoss("truncated", thr.sampson)

    def local_opt(m: Hypotheses) -> Hypotheses:
        return refine(
            m, data, thr, free, w_sampson=max(cfg.weight_sampson, 0.0), loss=lo_loss, max_iterations=cfg.lo_iterations
        )

    best, best_score = None, np.inf
    min_score, min_count = np.inf, 0
    starts = np.searchsorted(owner, np.arange(cfg.iterations + 1))
    for it in range(cfg.iterations):
        pick = -1
        for j in range(starts[it], starts[it + 1]):
            more, better = counts[j] > min_count, scores[j] < min_score
            if more or better:
                if more:
                    min_count = counts[j]
                if better:
                    min_score = scores[j]
                pick = j
                if scores[j] < best_score:
                    best, best_score = models[j], scores[j]
        if pick < 0:
            continue
        refined = local_opt(models[pick])
        info.refinements += 1
        sc, _ = score_models(refined, data, thr, r_scoring)
        if sc[0] < best_score:
            best, best_score = refined, sc[0]
    if best is None:
        info.inliers = np.zeros(n, bool)
        return None, info
    refined = local_opt(best)
    info.refinements += 1
    sc, _ = score_models(refined, data, thr, r_scoring)
    if sc[0] < best_score:
        best, best_score = refined, sc[0]
    inl = inlier_mask(best, data, thr, r_scoring)
    if inl.sum() > 3:
        loss = RobustLoss(cfg.final_loss, 0.5 * thr.sampson)
        best = refine(
            best,
            data.subset(inl),
            thr,
            free,
            w_sampson=max(cfg.weight_sampson, 0.0),
            loss=loss,
            max_iterations=cfg.final_iterations,
        )
        inl = inlier_mask(best, data, thr, r_scoring)
    info.score, info.num_inliers, info.inliers = float(best_score), int(inl.sum()), inl
    return best, info
