"""RANSAC's own spread: the mAA@10 of each estimator over seeds of the sampler, same pairs and depths.

    python benchmarks/ransac_spread.py [--dataset runs/statues/orbit] [--seeds 10] [--max-pairs 50]
                                       [--estimators H,H_a,H_f] [--work /tmp/ransac-spread]

A difference of mAA between two implementations of the same estimator (d2p-eval against the
reference's PoseLib fork, issue 40) means something only when it is larger than what a change of
the sampler's seed alone gives: this prints, per estimator, the mAA of every seed and their mean,
standard deviation, minimum and maximum, on the scene's first --max-pairs pairs (drawn as the
reference draws) with depth triangulated from the reference poses (d2p-eval's `gt`), and the pairs
with the widest spread of pose error over the seeds (few matches, as expected, widen it).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main() -> None:
    import numpy as np

    from d2p_eval.depth import GT, DepthMethod
    from d2p_eval.estimators import EstimatorSettings
    from d2p_eval.evaluate import RunOptions, run
    from d2p_eval.report import scene_metrics

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=Path("runs/statues/orbit"))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--max-pairs", type=int, default=50)
    parser.add_argument("--estimators", default="H,H_a,H_f")
    parser.add_argument("--work", type=Path, default=Path("/tmp/ransac-spread"))
    args = parser.parse_args()
    # --work: d2p-eval's output folder rule (a folder it did not write is refused); a seed's results
    # cached there by an earlier run are the same results, so they are reused, never removed
    estimators = tuple(args.estimators.split(","))
    maa: dict[str, list[float]] = {e: [] for e in estimators}
    errors: dict[tuple[str, str, str], list[float]] = {}
    matches: dict[tuple[str, str], int] = {}
    for seed in range(args.seeds):
        opts = RunOptions(estimators=estimators, settings=EstimatorSettings(seed=seed), max_pairs=args.max_pairs)
        records = run(args.dataset, [DepthMethod(GT, None)], args.work, opts)
        for row in scene_metrics(records):
            maa[row["estimator"]].append(row["maa_auc"])
        for r in records:
            errors.setdefault((r["estimator"], r["image1"], r["image2"]), []).append(float(r["pose_err_deg"]))
            matches[(r["image1"], r["image2"])] = int(r["num_matches"])
    print(f"{args.dataset}: {len(matches)} pairs, depth gt, {args.seeds} seeds")
    print(f"{'estimator':<10} {'mean':>7} {'std':>6} {'min':>7} {'max':>7}  per seed")
    for estimator, values in maa.items():
        v = np.array(values)
        print(
            f"{estimator:<10} {v.mean():7.2f} {v.std():6.2f} {v.min():7.2f} {v.max():7.2f}  "
            + " ".join(f"{x:.2f}" for x in v)
        )
    widest = sorted(errors.items(), key=lambda kv: np.ptp(kv[1]), reverse=True)[:5]
    print("widest pose-error spread over the seeds (estimator, pair, matches, min..max deg):")
    for (estimator, a, b), values in widest:
        print(f"  {estimator:<6} {a} {b} {matches[(a, b)]:>5}  {min(values):.2f}..{max(values):.2f}")


if __name__ == "__main__":
    main()
