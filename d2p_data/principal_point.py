"""The principal point as a measured quantity (issues 38 and 46).

COLMAP's mapper holds every camera's principal point at the image centre. A real lens's
optical centre is off it: by 8 px at 1536 px on Strecha's calibrated fountain-P11 and
Herz-Jesu-P8, which tilts every reference camera by about 0.3 deg and cannot be seen in the
residuals (the poses absorb it). The rule, applied to the model the gate passes (one camera
shared by the scene):

- **estimated jointly from the images and a model of real cameras.** The model is adjusted
  with the point free; the fitted point and its covariance (the adjustment's, scaled by the
  residuals, with SYSTEMATIC_FACTOR x the error bars' shared keypoint displacement added in
  quadrature) are one measurement, the prior below the other. A coordinate the images measure
  better than the prior (x on a horizontal ring, both on a facade) is placed by the product of
  the two normals, through the 2x2 covariance; one they see less well (y on the same ring, whose
  views turn about the vertical) is the prior's: at the centre, with the prior's standard
  deviation (the fit of such a coordinate is farther from the truth than its covariance says:
  _seen_only). The adjustment is not always as linear as its covariance says, so a few
  candidates (the product, the fit, each coordinate of both alone, the centre) are each
  adjusted with the point held there, the one of the highest posterior (the adjustment's own
  cost over its residual variance plus the prior's) is refined by parabolic steps along each
  seen coordinate, and the mode is published. Where one coordinate is the prior's, the images'
  answer for the other is the vertex of their cost along it with the first held (not the free
  fit, in which both moved): its standard deviation comes from there (_conditional_fit), times
  the images' spread: the cluster-robust variance of their answer with the cost split by track
  over the curvature's (_Search.spread), by which their likelihood is also tempered before the
  mode is sought again. How far the images and the prior disagree is recorded, and scales
  nothing (each is measured or sourced). `determined_by` names,
  per coordinate, which of the two is the tighter; `weakly_determined` says that the prior is,
  for at least one;
- **held at the centre, and said to be weakly determined**, where the adjustment's covariance
  of the intrinsics is singular: the images do not determine them at all (a narrow-field ring
  whose focal length and point trade against the poses); the prior is the point's standard
  deviation;
- **held at the centre, exactly**, for images that declare they were rendered by an ideal camera
  (`sfm.rendered`, a synthetic scene): a renderer puts it there.

The prior is a stated model of real cameras, not a constant fitted on the scenes it is judged
on: each coordinate of a camera's optical centre lies off the image centre by a zero-mean
normal offset whose standard deviation is what the calibrated devices in CALIBRATED_OFFSETS
(published calibration files of public datasets; neither the shared real scenes nor any rendered
geometry is among them) predict for a new camera: the root mean square of their offsets, a
fraction of the image's long side, widened by its own uncertainty from so few samples
(PRIOR_DOF).

The point's standard deviation (x, y) goes into every pair's error bar as a tilt of every
camera (d2p_data/error_bars.py); it is recorded in the gate's report and in scene.json, from
which `validate --deep` recomputes the same bars.
"""

from __future__ import annotations

import math

import numpy as np

from .io import colmap

# Calibrated devices (name, image width, height, cx, cy in the calibration's own convention,
# where pixel centres are integers so the image centre is ((w - 1) / 2, (h - 1) / 2)), from
# the calibration files the datasets publish:
CALIBRATED_OFFSETS = (
    # TUM RGB-D benchmark, freiburg1 Kinect RGB camera (Sturm et al., IROS 2012; ORB-SLAM's TUM1.yaml)
    ("TUM RGB-D freiburg1", 640, 480, 318.643040, 255.313989),
    # KITTI odometry sequences 00-02, camera 0 rectified (Geiger et al., CVPR 2012; ORB-SLAM's KITTI00-02.yaml)
    ("KITTI odometry 00-02 cam0", 1241, 376, 607.1928, 185.2157),
    # EuRoC MAV, both MT9V034 cameras of the rig (Burri et al., IJRR 2016; the sequences' cam0/cam1 sensor.yaml)
    ("EuRoC MAV cam0", 752, 480, 367.215, 248.375),
    ("EuRoC MAV cam1", 752, 480, 379.999, 255.238),
)


def _offset_fractions() -> list[float]:
    """Every calibrated coordinate's offset from the image centre, as a fraction of the long side."""
    out = []
    for _, width, height, cx, cy in CALIBRATED_OFFSETS:
        side = max(width, height)
        out += [(cx - (width - 1) / 2) / side, (cy - (height - 1) / 2) / side]
    return out


# The prior's scale per coordinate (about 1.35 % of the long side): the root mean square of the
# calibrated offsets.
PRIOR_SIGMA_FRACTION = math.sqrt(sum(v * v for v in _offset_fractions()) / len(_offset_fractions()))
# Its degrees of freedom. A scale measured on eight coordinates is itself uncertain: a new
# camera's offset is then Student-t with as many degrees of freedom (the predictive of a
# zero-mean normal whose variance is known only from those samples, under Jeffreys' prior on
# it), whose standard deviation is the scale x sqrt(nu / (nu - 2)), 1.15x for eight. The prior
# is the normal of that standard deviation: with the Student-t itself (its tails the images
# win in) the posterior's mean follows a free fit that wanders (a narrow-field ring's x +65 px
# with y at +371, for a true +19), and the search from it lost the mode (x +11.5 +- 12 px).
PRIOR_DOF = len(_offset_fractions())
# How far a shared keypoint displacement of s px moves the fitted point, in units of s. Measured
# against calibrated principal points: SIFT (s = 1 px) 2.1 px off on fountain-P11, 0.4 on
# Herz-Jesu-P8 with covariance sigmas of 0.6-0.7 px; ALIKED at 1024 px on 1536 (s = 2.25 px)
# 7.7 and 8.5 px off with covariance sigmas of 2.1 and 1.9 px: 2 gives those 4.9-5.0 px.
SYSTEMATIC_FACTOR = 2.0


def prior_sigma_px(width: int, height: int) -> float:
    """The prior's standard deviation per coordinate (px): the Student-t predictive's, the
    calibrated scale (PRIOR_SIGMA_FRACTION of the long side) x sqrt(nu / (nu - 2))."""
    return PRIOR_SIGMA_FRACTION * max(width, height) * math.sqrt(PRIOR_DOF / (PRIOR_DOF - 2))


def combine(shift_px, covariance_px, prior_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(mean, covariance) of the point from a measurement (shift from the centre, its 2x2
    covariance) and the zero-mean isotropic prior of standard deviation prior_px: the product of
    the two normals, written with the gain K = P (P + D)^-1 so that a nearly singular
    measurement (a coordinate the images hardly see) gives the prior, not an overflow."""
    data = np.asarray(covariance_px, dtype=np.float64)
    prior = prior_px**2 * np.eye(2)
    gain = prior @ np.linalg.inv(prior + data)
    mean = gain @ np.asarray(shift_px, dtype=np.float64)
    covariance = (np.eye(2) - gain) @ prior
    return mean, 0.5 * (covariance + covariance.T)


def decide(
    recon, *, fixed: bool, refine_focal: bool, refine_extra: bool, systematic_px: float = 0.0, rendered: bool = False
):
    """(model, record): the model with its principal point placed where the images and the prior
    agree (else the model itself) and the record of the decision: refined, reason, shift_px,
    sigma_px (the standard deviation the error bars carry), prior_sigma_px, determined_by.
    systematic_px: the error bars' shared keypoint displacement (d2p_data/error_bars.py), which
    the covariance cannot see: the fitted point's covariance adds (SYSTEMATIC_FACTOR x it)^2.
    rendered: the images declare an ideal camera (sfm.rendered), whose point is the image centre."""
    used = sorted({recon.image(i).camera_id for i in recon.reg_image_ids()})
    camera = recon.cameras[used[0]]
    prior = prior_sigma_px(camera.width, camera.height)
    record = {
        "refined": False,
        "prior_sigma_px": round(prior, 4),
        "sigma_px": [round(prior, 4)] * 2,
        "shift_px": [0.0, 0.0],
    }
    if fixed:
        return recon, {
            **record,
            "sigma_px": [0.0, 0.0],
            "reason": "the given intrinsics are held fixed (a calibrated camera)",
        }
    if rendered:  # held where the mapper holds it, which is where a renderer puts it
        return recon, {
            **record,
            "sigma_px": [0.0, 0.0],
            "reason": "the images were rendered by an ideal camera (sfm.rendered): the image centre",
        }
    if len(used) != 1:
        return recon, {**record, "reason": f"{len(used)} cameras: a principal point is refined for one shared camera"}
    fit = colmap.principal_point_fit(recon, refine_focal=refine_focal, refine_extra=refine_extra)
    if fit.covariance_px is None or not all(math.isfinite(v) for v in (*fit.shift_px, *np.ravel(fit.covariance_px))):
        return recon, {
            **record,
            "covariance_sigma_px": None,
            "weakly_determined": True,
            "determined_by": ["prior", "prior"],
            "reason": "the images do not determine it (the adjustment's covariance of the intrinsics is singular): "
            f"held at the centre with the {prior:.2f} px it is assumed to",
        }
    systematic_var = (SYSTEMATIC_FACTOR * systematic_px) ** 2
    measured_cov = np.asarray(fit.covariance_px) + systematic_var * np.eye(2)
    measured_sigma = np.sqrt(np.diag(measured_cov))
    by = ["images" if v < prior else "prior" for v in measured_sigma]
    seen = np.array([b == "images" for b in by])
    fitted = np.where(seen, np.asarray(fit.shift_px, dtype=np.float64), 0.0)
    mean, _ = combine(fitted, _seen_only(measured_cov, seen, prior), prior)
    search = _Search(recon, fit, prior, refine_focal=refine_focal, refine_extra=refine_extra)
    steps = np.where(seen, measured_sigma, 0.0)
    shift = search.most_probable(_candidates(fitted, mean), steps)
    # how much wider the images' answer is than their cost's curvature says, measured where it
    # is published; their likelihood is tempered by it and the mode sought again from the best
    # point tried, by one step of the finer width (the tempered mode lies within a standard
    # deviation of the first, towards the prior: the step's vertex reaches two steps)
    spread = search.spread(shift, seen, steps)
    weight = 1.0 / float(max(spread))
    if weight < 1.0:
        shift = search.most_probable([], steps * np.sqrt(spread), weight, fractions=REFINE_STEPS[-1:])
    else:
        shift = search.best(weight)
    # the images' own answer where the point is published: from the objective's true shape
    # along each seen coordinate, the others held where they are; the fit's where that is flat
    images = {c: v for c, (v, _) in search.tried.items()}
    images_at, images_cov = _conditional_fit(
        images,
        shift,
        seen,
        fitted,
        np.asarray(fit.covariance_px) / weight + systematic_var * np.eye(2),
        systematic_var,
        weight,
    )
    _, covariance = combine(images_at, _seen_only(images_cov, seen, prior), prior)
    sigma = np.sqrt(np.diag(covariance))
    chi = disagreement(images_at, images_cov, seen, prior)
    tried = [{"shift_px": list(c), "objective": round(search.objective(c, weight), 3)} for c in search.tried]
    return search.tried[shift][1], {
        **record,
        "refined": True,
        "fitted_shift_px": [round(v, 3) for v in fit.shift_px],
        "fitted_sigma_px": [round(float(v), 4) for v in measured_sigma],
        "conditional_shift_px": [round(float(v), 3) + 0.0 for v in images_at],
        "conditional_sigma_px": [round(float(v), 4) for v in np.sqrt(np.diag(images_cov))],
        "covariance_sigma_px": [round(v, 4) for v in fit.sigma_px],
        "images_spread": [round(float(v), 4) for v in spread],
        "systematic_px": round(systematic_px, 4),
        "shift_px": list(shift),
        "sigma_px": [round(float(v), 4) for v in sigma],
        "determined_by": by,
        "weakly_determined": "prior" in by,
        "disagreement": round(chi, 4),
        "candidates": tried,
        "reason": _reason(shift, sigma, measured_sigma, prior, chi),
    }


def disagreement(fitted, covariance: np.ndarray, seen: np.ndarray, prior: float) -> float:
    """How far the images' answer and the prior disagree, in standard deviations: sqrt(chi^2 /
    dof) of the seen coordinates against the prior, through the sum of their covariances; 0
    where no coordinate is seen. Recorded, and said in the reason where above 1: a camera the
    prior finds unlikely, or images less certain than their spread says. It scales nothing: the
    images' spread is measured (_Search.spread), the prior is a model of real cameras."""
    index = np.flatnonzero(seen)
    if index.size == 0:
        return 0.0
    d = np.asarray(fitted, dtype=np.float64)[index]
    total = np.asarray(covariance, dtype=np.float64)[np.ix_(index, index)] + prior**2 * np.eye(index.size)
    return math.sqrt(float(d @ np.linalg.solve(total, d)) / index.size)


def _seen_only(covariance: np.ndarray, seen: np.ndarray, prior: float) -> np.ndarray:
    """The measurement's covariance with each coordinate the images see less well than the prior
    made uninformative (uncorrelated, 10^12 priors wide): the prior alone places it. In such a
    coordinate the fit lies farther from the truth than its covariance says (rendered, the point
    at the centre: 30.7 +- 16.8 px on the orbit, -284 +- 29 px on a narrow-field ring; +16 +- 24
    px for a point 9.6 px the other way), because it trades against the distortion and the focal
    length, which the linearised covariance does not see; a product with it would move the
    point by a share of that error."""
    out = np.array(covariance, dtype=np.float64)
    for k in np.flatnonzero(~seen):
        out[k, :] = out[:, k] = 0.0
        out[k, k] = 1e12 * prior**2
    return out


def _rounded(shift) -> tuple[float, float]:
    """A point as it is tried and recorded: to a thousandth of a pixel (+ 0.0: never a -0.0)."""
    return tuple(round(float(v), 3) + 0.0 for v in shift)


def _candidates(fitted, mean) -> list[tuple[float, float]]:
    """The points tried, the normals' product first: it is the answer where the adjustment is as
    linear as its covariance assumes; the fit itself, each coordinate of both alone (the other at
    the centre) and the centre are the answers where it is not (a coordinate the images hardly
    see can wander hundreds of pixels, trading against the distortion and the focal length)."""
    fx, fy = _rounded(fitted)
    mx, my = _rounded(mean)
    out: list[tuple[float, float]] = []
    for c in ((mx, my), (fx, fy), (fx, 0.0), (mx, 0.0), (0.0, fy), (0.0, my), (0.0, 0.0)):
        if c not in out:
            out.append(c)
    return out


class _Search:
    """The points tried, each adjusted with the principal point held there: its images' cost
    (the adjustment's cost above the free fit's, over the residual variance: -2 log of their
    likelihood, however far from quadratic; where a coordinate trades against the distortion,
    the cost of holding it says so, not the covariance at the fit) and the adjusted model."""

    def __init__(self, recon, fit, prior: float, *, refine_focal: bool, refine_extra: bool):
        self.recon, self.prior = recon, prior
        self.refine = {"refine_focal": refine_focal, "refine_extra": refine_extra}
        self.noise = max(fit.residual_sigma_px, 1e-6) ** 2
        self.floor = colmap.squared_error_sum(fit.model)
        self.tried: dict[tuple[float, float], tuple[float, object]] = {}
        self._tracks: dict[tuple[float, float], np.ndarray] = {}

    def images(self, shift) -> float:
        shift = _rounded(shift)
        if shift not in self.tried:
            model = colmap.adjusted_at_principal_point(self.recon, shift, **self.refine)
            self.tried[shift] = (max(colmap.squared_error_sum(model) - self.floor, 0.0) / self.noise, model)
        return self.tried[shift][0]

    def objective(self, shift, weight: float = 1.0) -> float:
        """-2 log of the posterior: the images' cost, tempered by `weight` (1 / their spread), plus
        the prior's |shift|^2 / prior^2."""
        shift = _rounded(shift)
        return weight * self.images(shift) + (shift[0] ** 2 + shift[1] ** 2) / self.prior**2

    def best(self, weight: float = 1.0) -> tuple[float, float]:
        """The point of the lowest objective tried (the first of equals: the order they were tried)."""
        return min(self.tried, key=lambda c: self.objective(c, weight))

    def most_probable(
        self, candidates, steps_px: np.ndarray, weight: float = 1.0, fractions=None
    ) -> tuple[float, float]:
        """The mode: the best of the candidates and every point tried before, refined along each
        coordinate the images see (steps_px: its standard deviation, 0 for the others) by
        parabolic steps (`fractions` of it wide, REFINE_STEPS by default). The candidates are
        points of the linear answer; where the cost is not quadratic the mode lies between them
        (rendered, a narrow-field ring: the product at x +35.5 px, the mode at about +25, the
        truth +19.2)."""
        for shift in candidates:
            self.images(shift)
        best = self.best(weight)
        for fraction in REFINE_STEPS if fractions is None else fractions:
            for axis in np.flatnonzero(np.asarray(steps_px) > 0):
                best = _parabolic_step(
                    lambda s: self.objective(s, weight), best, int(axis), fraction * float(steps_px[axis])
                )
        return best

    def tracks(self, shift) -> np.ndarray:
        """A point tried: its cost per track (points in id order), over the residual variance."""
        shift = _rounded(shift)
        if shift not in self._tracks:
            self.images(shift)
            by_point = colmap.squared_errors_by_point(self.tried[shift][1])
            self._tracks[shift] = np.array([by_point[k] for k in sorted(by_point)]) / self.noise
        return self._tracks[shift]

    def spread(self, at, seen: np.ndarray, steps_px: np.ndarray) -> np.ndarray:
        """Per coordinate, the variance of the images' answer along it, the cluster-robust
        ("sandwich") estimate with the cost split by track, over the variance the cost's
        curvature gives (which assumes every observation's error independent); at least 1, and
        1 for a coordinate the images do not see. The observations of one point share an error
        (its patch's localisation bias, seen alike from neighbouring views), which the curvature
        counts as many independent ones: rendered rings, 1.1-1.5x wider in standard deviation
        (benchmarks/principal_point_probe.py). Measured on the three points tried nearest `at`
        along the coordinate, `at` and a last refinement step either side among them."""
        at = _rounded(at)
        out = np.ones(2)
        for axis in np.flatnonzero(seen):
            axis, other = int(axis), 1 - int(axis)
            step = REFINE_STEPS[-1] * float(steps_px[axis])
            for by in (-step, step):
                moved = list(at)
                moved[axis] += by
                self.images(moved)
            line = sorted((abs(c[axis] - at[axis]), c) for c in self.tried if c[other] == at[other])[:3]
            xs = np.array([c[axis] - at[axis] for _, c in line])
            costs = np.array([self.tracks(c) for _, c in line])
            if len({round(x, 3) for x in xs}) < 3:
                continue
            a_j, b_j, _ = np.polyfit(xs, costs, 2)
            a = float(np.sum(a_j))
            if not (a > 0 and math.isfinite(a)):
                continue
            vertex = -float(np.sum(b_j)) / (2 * a)
            scores = 2 * a_j * vertex + b_j  # each track's slope of the cost at the vertex
            out[axis] = max(1.0, float(np.sum(scores**2)) / (4 * a))
        return out


# The refinement's steps, in standard deviations of the coordinate: a first step across the
# width of the fit's own uncertainty, a second at half of it around the point the first found.
REFINE_STEPS = (1.0, 0.5)


def _conditional_fit(
    images: dict, at, seen: np.ndarray, fitted, covariance: np.ndarray, systematic_var: float, weight: float = 1.0
):
    """(the images' point, its covariance) where the point is published (`at`): per seen
    coordinate, the vertex and curvature of the parabola through the three points tried along
    it nearest `at` (the others held at `at`) of the images' cost (`images`: point -> cost),
    the curvature's variance over `weight` (their spread) plus the systematic displacement's
    (`systematic_var`, px^2). The free fit is the images' answer where the cost is quadratic and
    the other coordinate free; where that coordinate is held (unseen, at the centre) or the cost
    is far from quadratic it is not (rendered, a narrow-field ring: x fitted +65 +- 7.9 px with
    y wandering to +371; along x with y at the centre, the images' cost has its vertex at about
    +31, 4 px wide). Where both are seen, the free fit is the images' joint answer and
    `covariance` (the fit's, tempered and with the systematic share) their marginal one, and is
    kept; so is it for a seen coordinate whose three points are not on a parabola opening
    upwards."""
    at = tuple(float(v) for v in at)
    centre = np.where(seen, np.asarray(fitted, dtype=np.float64), 0.0)
    out = np.array(covariance, dtype=np.float64)
    if seen.sum() != 1:
        return centre, out
    axis = int(np.flatnonzero(seen)[0])
    other = 1 - axis
    line = sorted((abs(c[axis] - at[axis]), c[axis], v) for c, v in images.items() if c[other] == at[other])[:3]
    if len(line) < 3:
        return centre, out
    xs = np.array([p[1] for p in line])
    a, b, _ = np.polyfit(xs - at[axis], [p[2] for p in line], 2)
    if not (a > 0 and np.isfinite(a) and np.isfinite(b)):
        return centre, out
    centre[axis] = at[axis] - b / (2 * a)
    out[axis, :] = out[:, axis] = 0.0
    out[axis, axis] = 1.0 / (a * weight) + systematic_var
    return centre, out


def _parabolic_step(objective, best: tuple[float, float], axis: int, step: float) -> tuple[float, float]:
    """The best of `best`, its two neighbours `step` away along `axis` and the vertex of the
    parabola through the three (where it opens upwards; at most two steps away)."""

    def moved(by: float) -> tuple[float, float]:
        out = list(best)
        out[axis] += by
        return _rounded(out)

    f0, below, above = objective(best), objective(moved(-step)), objective(moved(step))
    points = [(f0, best), (below, moved(-step)), (above, moved(step))]
    curvature = below + above - 2.0 * f0
    if curvature > 0:
        vertex = float(np.clip(step * (below - above) / (2.0 * curvature), -2.0 * step, 2.0 * step))
        points.append((objective(moved(vertex)), moved(vertex)))
    return min(points, key=lambda p: p[0])[1]


def _reason(shift, sigma, measured_sigma, prior: float, chi: float = 0.0) -> str:
    parts = []
    for axis, moved, own, seen in zip("xy", shift, sigma, measured_sigma):
        source = "the images" if seen < prior else f"the {prior:.2f} px prior (the images: {seen:.2f} px)"
        parts.append(f"{axis} {moved:+.1f} +- {own:.2f} px, set by {source}")
    if chi > 1.0:
        return (
            f"placed from the centre where the images and the prior disagree ({chi:.1f} sigma: a camera the "
            "prior finds unlikely): " + "; ".join(parts)
        )
    return "placed from the centre where the images and the prior agree: " + "; ".join(parts)


def recorded_sigma(meta: dict) -> list[float]:
    """The principal point's standard deviation (x, y px) a scene's record (scene.json's gate
    section) gives its error bars; [0, 0] for a scene gated before the rule. Anything but two
    finite numbers within [0, MAX_RECORDED_SIGMA_PX] is refused: validate recomputes bars with it."""
    record = (meta.get("gate") or {}).get("principal_point") if isinstance(meta, dict) else None
    if record is None:
        return [0.0, 0.0]
    values = record.get("sigma_px") if isinstance(record, dict) else None
    if not (
        isinstance(values, list)
        and len(values) == 2
        and all(
            isinstance(v, (int, float))
            and not isinstance(v, bool)
            and math.isfinite(v)
            and 0 <= v <= MAX_RECORDED_SIGMA_PX
            for v in values
        )
    ):
        raise ValueError(
            f"gate.principal_point.sigma_px is {values!r}, not two numbers in [0, {MAX_RECORDED_SIGMA_PX:g}] px"
        )
    return [float(v) for v in values]


MAX_RECORDED_SIGMA_PX = 1000.0
