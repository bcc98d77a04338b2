"""Seconds per pair of every d2p-eval estimator against poselib's 5-point estimator (B), same pairs, same run.

    python benchmarks/eval.py [--pairs 6] [--matches 2048] [--iterations 1000] [--estimators H,H_a,...]

Pairs are synthetic (d2p_eval.synthetic): 2048 matches, 0.5 px noise, 30 % outliers, depth
with 5 % multiplicative noise. Every estimator runs on the same pairs in this process (one
warm-up call each), interleaved: pair by pair, all estimators in turn, so a change in machine
load hits every estimator alike. The ratio column is median time / median time of B measured
in this run, so machine speed cancels. The goal of the evaluator issue: H <= 5x B.
Also prints each estimator's median pose error, so a faster but wrong change shows up.
"""

from __future__ import annotations

import argparse
import os
import time

# One BLAS thread, as the evaluator's --jobs workers use: the GEMMs are small, and threads only
# add noise to the timings. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import d2p_data  # noqa: F401  (loads zlib before pycolmap)
from d2p_eval.estimators import DEFAULT_ESTIMATORS, EstimatorSettings, make_estimator
from d2p_eval.geometry import pose_error_deg
from d2p_eval.synthetic import synthetic_pair


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=6)
    parser.add_argument("--matches", type=int, default=2048)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--estimators", default=",".join(DEFAULT_ESTIMATORS))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    pairs = [synthetic_pair(rng, n=args.matches, noise_px=0.5, outliers=0.3, depth_noise=0.05)
             for _ in range(args.pairs)]
    settings = EstimatorSettings(iterations=args.iterations)
    names = ["B"] + [n for n in args.estimators.split(",") if n and n != "B"]
    print(f"{len(pairs)} pairs, {len(pairs[0].kp1)} matches, {args.iterations} iterations")
    print(f"{'estimator':10s} {'median s/pair':>14s} {'ratio to B':>11s} {'median err deg':>15s}")
    estimators = {name: make_estimator(name, settings) for name in names}
    for est in estimators.values():
        est(pairs[0])  # warm-up: imports, first allocations
    times = {name: [] for name in names}
    errors = {name: [] for name in names}
    for pair in pairs:
        for name, est in estimators.items():
            start = time.perf_counter()
            out = est(pair)
            times[name].append(time.perf_counter() - start)
            errors[name].append(pose_error_deg(out.R, out.t, pair.R_gt, pair.t_gt))
    base = float(np.median(times["B"]))
    for name in names:
        median = float(np.median(times[name]))
        print(f"{name:10s} {median:14.4f} {median / base:11.2f} {float(np.median(errors[name])):15.3f}")


if __name__ == "__main__":
    main()
