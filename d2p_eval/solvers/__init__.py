"""Depth-aware relative pose: minimal solvers, batched LO-RANSAC and robust refinement.

Written from the math in ../shared/docs/solvers.md (the RePoseD family). Every model is
`(R, t, s, u, v, q)`: a 3D point of image 1 is `(d1 + u) [x1/q, 1]`, the same point in
image 2 is `s (d2 + v) [x2/q, 1]`, and `X2 = R X1 + t`. `x` are the estimator's working
coordinates: normalised camera coordinates for the calibrated estimators (q = 1), centred and
rescaled pixels for the shared-focal ones (q = focal length in those units).
"""

from .hypotheses import Hypotheses

__all__ = ["Hypotheses"]
