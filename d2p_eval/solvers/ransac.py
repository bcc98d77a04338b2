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

from .models import Models, PairData, reprojection, rodrigues, sampson, sampson_sq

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


# ---------------------------------------------------------------- scoring


def score_models(models: Models, data: PairData, thr: Thresholds, reprojection_scoring: bool):
    """MSAC score and inlier count of each model: Sampson (hybrid) or symmetric reprojection (R)."""
    scores = np.empty(len(models))
    counts = np.empty(len(models), np.int64)
    for start in range(0, len(models), SCORE_CHUNK):
        chunk = models[start:start + SCORE_CHUNK]
        sq = _scoring_sq(chunk, data, thr, reprojection_scoring)
        if reprojection_scoring:
            r1, r2 = sq
            t2 = thr.reproj**2
            scores[start:start + len(chunk)] = np.minimum(r1, t2).sum(1) + np.minimum(r2, t2).sum(1)
            counts[start:start + len(chunk)] = ((r1 < t2) & (r2 < t2)).sum(1)
        else:
            t2 = np.float32(thr.sampson**2)
            scores[start:start + len(chunk)] = np.minimum(sq, t2).sum(1, dtype=np.float64)
            counts[start:start + len(chunk)] = (sq < t2).sum(1)
    return scores, counts


def _scoring_sq(models: Models, data: PairData, thr: Thresholds, reprojection_scoring: bool, single: bool = True):
    if not reprojection_scoring:
        return sampson_sq(models, data, single)
    fwd, bwd, ok1, ok2 = reprojection(models, data)
    r1 = fwd[:, 0] ** 2
    r1 += fwd[:, 1] ** 2
    r1[~ok1] = np.inf
    r2 = bwd[:, 0] ** 2
    r2 += bwd[:, 1] ** 2
    r2[~ok2] = np.inf
    return r1, r2


def inlier_mask(model: Models, data: PairData, thr: Thresholds, reprojection_scoring: bool) -> np.ndarray:
    sq = _scoring_sq(model, data, thr, reprojection_scoring, single=False)
    if reprojection_scoring:
        return (sq[0][0] < thr.reproj**2) & (sq[1][0] < thr.reproj**2)
    return sq[0] < thr.sampson**2


# ---------------------------------------------------------------- robust least squares


def _residuals(models: Models, data: PairData, thr: Thresholds, w_sampson: float):
    """(B, N, 5) residual vectors [sqrt(w) e_S, sqrt(lam) r_fwd, sqrt(lam) r_bwd] and (B, N, 3)
    validity of the three blocks (a reprojection behind the camera is invalid)."""
    fwd, bwd, ok1, ok2 = reprojection(models, data)
    sl = np.sqrt(thr.lam)
    B, N = ok1.shape
    r = np.empty((B, N, 5))
    r[..., 0] = np.sqrt(w_sampson) * sampson(models, data) if w_sampson > 0 else 0.0
    r[..., 1:3] = sl * np.swapaxes(fwd, 1, 2)
    r[..., 3:5] = sl * np.swapaxes(bwd, 1, 2)
    valid = np.stack([np.full((B, N), w_sampson > 0), ok1, ok2], -1)
    return r, valid


class RobustLoss:
    """rho(x) of a squared block norm x, and its derivative (the IRLS weight)."""

    def __init__(self, kind: str, c: float):
        self.kind, self.c2 = kind, c * c

    def rho(self, x: np.ndarray) -> np.ndarray:
        if self.kind == "truncated":
            return np.minimum(x, self.c2)
        if self.kind == "cauchy":
            return self.c2 * np.log1p(x / self.c2)
        if self.kind == "truncated_cauchy":
            return np.where(x <= self.c2, self.c2 * np.log1p(np.minimum(x, self.c2) / self.c2), self.c2 * np.log(2.0))
        raise ValueError(f"unknown loss {self.kind!r}")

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


def apply_step(model: Models, delta: np.ndarray, free: FreeParams) -> Models:
    """Models (B) from one model and B parameter steps [w(3), t(3), s, (u, v), (q)]."""
    delta = np.atleast_2d(delta)
    B = delta.shape[0]
    R = rodrigues(delta[:, :3]) @ model.R[0]
    t = model.t[0] + delta[:, 3:6]
    s = model.s[0] + delta[:, 6]
    k = 7
    u = np.full(B, model.u[0])
    v = np.full(B, model.v[0])
    if free.shift:
        u, v = u + delta[:, k], v + delta[:, k + 1]
        k += 2
    q = np.full(B, model.q[0]) + (delta[:, k] if free.focal else 0.0)
    return Models(R, t, s, u, v, q)


def _step_sizes(model: Models, data: PairData, free: FreeParams) -> np.ndarray:
    d1 = float(np.mean(np.abs(data.d1))) or 1.0
    d2 = float(np.mean(np.abs(data.d2))) or 1.0
    h = [1e-7] * 3 + [1e-7 * max(float(np.linalg.norm(model.t[0])), 1e-2 * d1)] * 3 + [1e-7 * max(abs(float(model.s[0])), 1e-9)]
    if free.shift:
        h += [1e-7 * d1, 1e-7 * d2]
    if free.focal:
        h.append(1e-7 * float(model.q[0]))
    return np.array(h)


def _cost_and_blocks(model: Models, data: PairData, thr: Thresholds, w_s: float, loss: RobustLoss):
    """Robust cost of one model over all points, with its squared block norms (N, 3) and their
    validity, computed without residual vectors; the blocks also pick the next LM step's points."""
    fwd, bwd, ok1, ok2 = reprojection(model, data)
    lam = thr.lam
    sq = np.empty((len(data), 3))
    sq[:, 0] = w_s * sampson_sq(model, data)[0] if w_s > 0 else 0.0
    sq[:, 1] = lam * (fwd[0, 0] ** 2 + fwd[0, 1] ** 2)
    sq[:, 2] = lam * (bwd[0, 0] ** 2 + bwd[0, 1] ** 2)
    valid = np.stack([np.full(len(data), w_s > 0), ok1[0], ok2[0]], -1)
    cost = np.where(valid, loss.rho(sq), loss.invalid_cost)
    if w_s <= 0:
        cost[:, 0] = 0.0
    return float(cost.sum()), sq, valid


def refine(model: Models, data: PairData, thr: Thresholds, free: FreeParams, *, w_sampson: float,
           loss: RobustLoss, max_iterations: int, gradient_tol: float = 1e-10, step_tol: float = 1e-8,
           cost_tol: float | None = None) -> Models:
    """Levenberg–Marquardt on the robust hybrid cost (IRLS weights per residual block).

    Jacobians are forward differences, evaluated as one batch of perturbed models on the points
    whose blocks currently carry weight (one vectorised pass instead of one per parameter); the
    cost of an accepted step supplies the next step's weights, so each iteration evaluates all
    points once."""
    if len(data) == 0:
        return model
    cost_tol = COST_TOL if cost_tol is None else cost_tol
    P = free.count
    h = _step_sizes(model, data, free)
    steps = np.vstack([np.zeros(P), np.diag(h)])
    cost, sq, valid = _cost_and_blocks(model, data, thr, w_sampson, loss)
    lam = 1e-3
    for _ in range(max_iterations):
        w_block = np.where(valid, loss.weight(sq), 0.0)  # (N, 3)
        active = np.any(w_block > 0, axis=1)
        if not active.any():
            break
        sub = data.subset(active)
        r, _ = _residuals(apply_step(model, steps, free), sub, thr, w_sampson)
        J = (r[1:] - r[0][None]) / h[:, None, None]  # (P, Na, 5)
        w = np.repeat(w_block[active], [1, 2, 2], axis=1)  # (Na, 5)
        Jw = J * w[None]
        H = np.einsum("pnk,qnk->pq", Jw, J)
        g = np.einsum("pnk,nk->p", Jw, r[0])
        if np.max(np.abs(g)) < gradient_tol:
            break
        improved = converged = False
        while lam < 1e10:
            A = H + lam * np.diag(np.diag(H) + 1e-12)
            try:
                delta = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = apply_step(model, delta, free)
            new_cost, new_sq, new_valid = _cost_and_blocks(trial, data, thr, w_sampson, loss)
            if new_cost < cost:
                converged = cost - new_cost < cost_tol * cost
                model, cost, sq, valid, improved = trial, new_cost, new_sq, new_valid, True
                lam = max(lam / 10, 1e-10)
                break
            lam *= 10
        if not improved or converged or np.linalg.norm(delta) < step_tol:
            break
    return model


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
    """Best model (a Models of length 1, or None) and RansacInfo."""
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

    def local_opt(m: Models) -> Models:
        return refine(m, data, thr, free, w_sampson=max(cfg.weight_sampson, 0.0), loss=lo_loss,
                      max_iterations=cfg.lo_iterations)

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
        best = refine(best, data.subset(inl), thr, free, w_sampson=max(cfg.weight_sampson, 0.0), loss=loss,
                      max_iterations=cfg.final_iterations)
        inl = inlier_mask(best, data, thr, r_scoring)
    info.score, info.num_inliers, info.inliers = float(best_score), int(inl.sum()), inl
    return best, info
