"""A D2P-size evaluation on 2 cores: `d2p-eval run` end to end on synthetic scenes, projected to
the benchmark's size (24 scenes x 250 pairs, one depth method, every estimator and the baselines).

    python benchmarks/eval_scale.py [--scenes 2] [--pairs 250] [--matches 2048] [--jobs 2]
                                    [--work /tmp/d2p-eval-scale]

Inputs, written under --work from fixed seeds: each scene is a pycolmap synthetic
reconstruction (23 PINHOLE cameras of 1024 x 768, 12000 points, every point seen by every
camera); each pair's matches are `--matches` of the common points, with 1 px Gaussian noise
and 25 % of the second keypoints replaced by uniform outliers (the hard pair set of
benchmarks/eval.py); the depth method is the true depth with 10 % multiplicative noise, written
at each observed point's pixel and its 3 x 3 neighbourhood (d2p-eval reads depth at the
keypoint's pixel). Matches are given in the reference HDF5 layout, so no SIFT runs.

The run is the command a user types (`d2p-eval run --no-gt --jobs N`), timed from start to
exit; the projection multiplies its seconds per pair (imports and start-up included) by
24 x 250 pairs. The last line is that projection as a share of the issue's hour.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

D2P_SCENES, D2P_PAIRS = 24, 250
SIZE = (1024, 768)


def write_scene(root: Path, name: str, seed: int, num_pairs: int, num_matches: int) -> None:
    """A scene folder under root/statues/, its matches file under root/matches/ and its depth
    maps under root/depth/noisy/<name>/."""
    import pycolmap

    import d2p_data  # noqa: F401  (loads zlib before pycolmap)
    from d2p_data.io.reference_layout import write_matches_h5

    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1,
        num_cameras_per_rig=1,
        num_frames_per_rig=23,
        num_points3D=12000,
        camera_width=SIZE[0],
        camera_height=SIZE[1],
        camera_model_id=pycolmap.CameraModelId.PINHOLE,
        camera_params=[900.0, 900.0, SIZE[0] / 2, SIZE[1] / 2],
    )
    pycolmap.set_random_seed(seed)
    recon = pycolmap.synthesize_dataset(options)
    scene = root / "statues" / name
    (scene / "images").mkdir(parents=True)
    (scene / "sparse").mkdir()
    recon.write(scene / "sparse")
    rng = np.random.default_rng(seed)
    observed, depth_dir = {}, root / "depth" / "noisy" / name
    depth_dir.mkdir(parents=True)
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        (scene / "images" / image.name).write_bytes(b"")  # matches are given: pixels are not read
        pose = image.cam_from_world()
        depth = np.full(SIZE[::-1], np.nan, np.float32)
        points = {}
        for p in image.points2D:
            if not p.has_point3D():
                continue
            z = (pose * recon.point3D(p.point3D_id).xyz)[2] * np.exp(rng.normal(scale=0.10))
            points[p.point3D_id] = np.asarray(p.xy, float)
            x, y = int(p.xy[0]), int(p.xy[1])
            depth[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2] = z
        observed[image.name] = points
        np.save(depth_dir / f"{Path(image.name).stem}.npy", depth)
    names = sorted(observed)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]][:num_pairs]
    (scene / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    matches = {}
    for a, b in pairs:
        common = np.array(sorted(set(observed[a]) & set(observed[b])))
        chosen = rng.choice(common, size=min(num_matches, len(common)), replace=False)
        m = np.array([np.r_[observed[a][p], observed[b][p]] for p in chosen])
        m += rng.normal(scale=1.0, size=m.shape)
        bad = rng.random(len(m)) < 0.25
        m[bad, 2:] = rng.uniform([0, 0], SIZE, size=(int(bad.sum()), 2))
        matches[(a, b)] = np.clip(m, 0, [SIZE[0] - 0.1, SIZE[1] - 0.1] * 2)
    (root / "matches").mkdir(exist_ok=True)
    write_matches_h5(root / "matches" / f"{name}.h5", matches, {"matcher": "synthetic"})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--pairs", type=int, default=250, help="pairs per scene (at most 253)")
    parser.add_argument("--matches", type=int, default=2048)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2p-eval-scale"))
    args = parser.parse_args()
    shutil.rmtree(args.work, ignore_errors=True)
    data = args.work / "data"
    start = time.perf_counter()
    for k in range(args.scenes):
        write_scene(data, f"synth{k:02d}", seed=k, num_pairs=args.pairs, num_matches=args.matches)
    print(
        f"wrote {args.scenes} scenes x {args.pairs} pairs x {args.matches} matches in "
        f"{time.perf_counter() - start:.0f} s"
    )

    command = [
        sys.executable,
        "-c",
        "from d2p_eval.cli import main; main()",
        "run",
        "--dataset",
        str(data / "statues"),
        "--out",
        str(args.work / "res"),
        "--depth",
        str(data / "depth" / "noisy"),
        "--matches",
        str(data / "matches"),
        "--no-gt",
        "--jobs",
        str(args.jobs),
        "--json",
    ]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"d2p-eval run failed ({done.returncode}):\n{done.stderr[-3000:]}")
    summary = json.loads(done.stdout)
    with open(args.work / "res" / "pairs.csv", newline="") as fh:
        records = list(csv.DictReader(fh))
    pairs = args.scenes * args.pairs
    per_pair = wall / pairs
    projected = per_pair * D2P_SCENES * D2P_PAIRS
    runtimes: dict[str, list[float]] = {}
    for r in records:
        runtimes.setdefault(f"{r['depth']}/{r['estimator']}", []).append(float(r["runtime_s"]))
    print(
        f"d2p-eval run --jobs {args.jobs}: {pairs} pairs, {len(records)} pose estimates in {wall:.0f} s "
        f"= {per_pair:.3f} s per pair ({summary['computed']} computed)"
    )
    print(
        "median seconds per pair and estimator: "
        + ", ".join(f"{name} {np.median(v):.3f}" for name, v in sorted(runtimes.items()))
    )
    print(
        f"projected D2P size ({D2P_SCENES} x {D2P_PAIRS} pairs): {projected / 60:.1f} min, "
        f"{projected / 3600:.2f} of the hour"
    )


if __name__ == "__main__":
    main()
