"""Seconds per pair of every d2p-eval estimator against poselib's 5-point estimator (B), same pairs, same run.

    python benchmarks/eval.py [--pairs 6] [--matches 2048] [--iterations 1000] [--estimators H,H_a,...]
                              [--save poses.npz] [--compare poses.npz]

Inputs: synthetic pairs (d2p_eval.synthetic), generated from fixed seeds, in two sets:
  easy  0.5 px image noise,  5 % multiplicative depth noise, 30 % outliers;
  hard  1 px image noise,   10 % multiplicative depth noise, 25 % outliers (like the reference
        implementation's own test pairs: local optimisation needs many more LM iterations).
Every estimator runs on the same pairs in this process (one warm-up call each), interleaved:
pair by pair, all estimators in turn, so a change in machine load hits every estimator alike.
Each ratio column is median time / median time of B on the same set in this run, so machine
speed cancels. Goal of issue 17: H <= 3x B and every other hybrid or R variant <= 4x B, on the
hard set. The median pose error is printed too, so a faster but wrong change shows up.

--save writes every estimate (R, t per pair) to a file; --compare reads such a file and prints,
per estimator, the median and maximum rotation difference between the two runs' estimates (a
speed-up must not change what is estimated). The last line is the ratio of H to B on the hard set.
"""

from __future__ import annotations

import argparse
import os
import time

# One BLAS thread, as d2p-eval runs: the GEMMs are small, and threads only add noise to the
# timings. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import d2p_data  # noqa: F401,E402  (loads zlib before pycolmap)
from d2p_eval.estimators import DEFAULT_ESTIMATORS, EstimatorSettings, make_estimator  # noqa: E402
from d2p_eval.geometry import pose_error_deg, rotation_error_deg  # noqa: E402
from d2p_eval.synthetic import synthetic_pair  # noqa: E402

PAIR_SETS = {  # name: (seed, image noise px, outlier share, multiplicative depth noise)
    "easy": (0, 0.5, 0.30, 0.05),
    "hard": (1, 1.0, 0.25, 0.10),
}


def make_pairs(name: str, count: int, matches: int):
    seed, noise, outliers, depth_noise = PAIR_SETS[name]
    rng = np.random.default_rng(seed)
    return [
        synthetic_pair(rng, n=matches, noise_px=noise, outliers=outliers, depth_noise=depth_noise) for _ in range(count)
    ]


def run_set(pairs, estimators: dict):
    """Per estimator: seconds per pair, pose errors and the estimates (R, t), pair by pair."""
    for est in estimators.values():
        est(pairs[0])  # warm-up: imports, first allocations
    times = {name: [] for name in estimators}
    errors = {name: [] for name in estimators}
    poses = {name: [] for name in estimators}
    for pair in pairs:
        for name, est in estimators.items():
            start = time.perf_counter()
            out = est(pair)
            times[name].append(time.perf_counter() - start)
            errors[name].append(pose_error_deg(out.R, out.t, pair.R_gt, pair.t_gt))
            R = np.full((3, 3), np.nan) if out.R is None else np.asarray(out.R)
            t = np.full(3, np.nan) if out.t is None else np.asarray(out.t)
            poses[name].append(np.c_[R, t])
    return times, errors, {name: np.array(p) for name, p in poses.items()}


def rotation_differences(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between two runs' rotations, pair by pair (NaN where either failed)."""
    out = np.full(len(a), np.nan)
    for i, (Pa, Pb) in enumerate(zip(a, b)):
        if np.all(np.isfinite(Pa)) and np.all(np.isfinite(Pb)):
            out[i] = rotation_error_deg(Pa[:, :3], Pb[:, :3])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=6, help="pairs per set")
    parser.add_argument("--matches", type=int, default=2048)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--estimators", default=",".join(DEFAULT_ESTIMATORS))
    parser.add_argument("--sets", default="easy,hard")
    parser.add_argument("--save", help="write every estimate to this .npz")
    parser.add_argument("--compare", help="an .npz from --save: print rotation differences to it")
    args = parser.parse_args()
    settings = EstimatorSettings(iterations=args.iterations)
    names = ["B"] + [n for n in args.estimators.split(",") if n and n != "B"]
    sets = [s for s in args.sets.split(",") if s]
    print(f"{args.pairs} pairs per set, {args.matches} matches, {args.iterations} iterations")
    results = {}
    for set_name in sets:
        estimators = {name: make_estimator(name, settings) for name in names}
        results[set_name] = run_set(make_pairs(set_name, args.pairs, args.matches), estimators)

    header = f"{'estimator':10s}"
    for set_name in sets:
        header += f" {set_name + ' s/pair':>12s} {set_name + ' x B':>9s} {set_name + ' err':>9s}"
    print(header)
    for name in names:
        line = f"{name:10s}"
        for set_name in sets:
            times, errors, _ = results[set_name]
            median, base = float(np.median(times[name])), float(np.median(times["B"]))
            line += f" {median:12.4f} {median / base:9.2f} {float(np.nanmedian(errors[name])):9.3f}"
        print(line)

    saved = {f"{s}/{n}": results[s][2][n] for s in sets for n in names}
    if args.save:
        np.savez(args.save, **saved)
    if args.compare:
        old = np.load(args.compare)
        print(f"rotation difference to {args.compare} (deg): median / max per set")
        for name in names:
            line = f"{name:10s}"
            for set_name in sets:
                key = f"{set_name}/{name}"
                if key not in old:
                    line += f" {'-':>23s}"
                    continue
                diff = rotation_differences(saved[key], old[key])
                line += f" {float(np.nanmedian(diff)):11.5f} {float(np.nanmax(diff)):11.5f}"
            print(line)
    if "hard" in results:
        times = results["hard"][0]
        if "H" in times:
            print(f"H / B on the hard set: {float(np.median(times['H'])) / float(np.median(times['B'])):.2f}x")


if __name__ == "__main__":
    main()
