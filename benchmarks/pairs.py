"""pairs stage on a large model against a straightforward per-pair loop, in the same run.

    python benchmarks/pairs.py [--images 500] [--points 20000]

The model is pycolmap's synthetic scene (every point seen by every image), with observations
dropped as a video would see them: each point stays visible in a run of consecutive images
(2 to 2 * --half-track + 1 long), so neighbours in time share many points and far images none.
The loop is the reference rule written plainly
(dicts of point ids, set intersections, one pair at a time); both give the same pairs.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

import d2p_data  # noqa: F401  (loads zlib before pycolmap)
from d2p_data.io.colmap import observations
from d2p_data.protocol import covisibility


def per_pair_loop(recon, min_covisible=20, min_overlap=0.1) -> set[tuple[int, int]]:
    images = [recon.image(i) for i in sorted(recon.reg_image_ids())]
    pts = [{p.point3D_id: p.xy for p in im.points2D if p.has_point3D()} for im in images]
    valid = set()
    for a, b in itertools.combinations(range(len(images)), 2):
        common = pts[a].keys() & pts[b].keys()
        if len(common) < max(2, min_covisible):
            continue
        areas = []
        for k in (a, b):
            xy = np.array([pts[k][p] for p in common])
            size = images[k].camera.width * images[k].camera.height
            areas.append(np.prod(xy.max(0) - xy.min(0)) / size)
        if min(areas) >= min_overlap:
            valid.add((a, b))
    return valid


def main() -> None:
    import pycolmap

    parser = argparse.ArgumentParser()
    parser.add_argument("--images", type=int, default=500)
    parser.add_argument("--points", type=int, default=20000)
    parser.add_argument("--half-track", type=int, default=8)
    args = parser.parse_args()
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1,
        num_cameras_per_rig=1,
        num_frames_per_rig=args.images,
        num_points3D=args.points,
        camera_width=1024,
        camera_height=768,
    )
    pycolmap.set_random_seed(0)
    recon = pycolmap.synthesize_dataset(options)
    rng = np.random.default_rng(0)
    ids = sorted(recon.point3D_ids())
    centre = dict(zip(ids, rng.integers(0, args.images, len(ids))))
    half = dict(zip(ids, rng.integers(1, args.half_track + 1, len(ids))))
    for n, image_id in enumerate(sorted(recon.reg_image_ids())):
        image = recon.image(image_id)
        for k in image.get_observation_point2D_idxs():
            pid = image.points2D[k].point3D_id
            if abs(n - centre[pid]) > half[pid]:
                recon.delete_observation(image_id, k)
    print(
        f"model: {recon.num_reg_images()} images, {recon.num_points3D()} points, "
        f"{recon.compute_num_observations()} observations"
    )
    start = time.perf_counter()
    i, j, count, overlap = covisibility(observations(recon))
    ours = time.perf_counter() - start
    mine = {(int(a), int(b)) for a, b, c, o in zip(i, j, count, overlap) if c >= 20 and o >= 0.1}
    start = time.perf_counter()
    loop = per_pair_loop(recon)
    baseline = time.perf_counter() - start
    print(
        f"pairs stage (vectorised): {ours:.2f} s, per-pair loop: {baseline:.2f} s, "
        f"speed-up {baseline / ours:.1f}x; same valid pairs: {mine == loop} ({len(mine)})"
    )


if __name__ == "__main__":
    main()
