"""What single-threaded bundle adjustment costs, and what multi-threaded costs in reproducibility.

    python benchmarks/bundle_threads.py [--fps 2.4] [--repeat 3]

Builds the bundled orbit video through sfm at --fps (2.4 FPS: 72 frames, well above the
50,000 residuals where COLMAP lets Ceres use threads), then adjusts the same model as the
gate does (focal length and distortion refined) --repeat times with one thread and with all
the cores this process may use, interleaved. Prints the median seconds of each, their ratio,
and how many distinct models each thread count produced (1 means reproducible).
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import d2p_data  # noqa: F401  (loads zlib before pycolmap)

REPO = Path(__file__).resolve().parents[1]


def adjust(model_dir: Path, out: Path, threads: int) -> tuple[float, str]:
    import pycolmap

    recon = pycolmap.Reconstruction(model_dir)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_extra_params = True
    options.print_summary = False
    options.ceres.solver_options.num_threads = threads
    start = time.perf_counter()
    pycolmap.bundle_adjustment(recon, options)
    seconds = time.perf_counter() - start
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    recon.write(out)
    digest = hashlib.sha256(b"".join((out / n).read_bytes() for n in sorted(p.name for p in out.iterdir())))
    return seconds, digest.hexdigest()


def main() -> None:
    from d2p_data.ingest import ingest
    from d2p_data.manifest import SceneSpec
    from d2p_data.parallel import available_cores

    parser = argparse.ArgumentParser()
    parser.add_argument("--fps", type=float, default=2.4)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp())
    try:
        spec = SceneSpec(
            name="orbit", category="statues", source=REPO / "examples" / "orbit" / "orbit.mp4", anonymise=False
        )
        scene = ingest(spec, work / "runs", until="sfm", overrides={"frames": {"fps": args.fps}}).scene
        import pycolmap

        recon = pycolmap.Reconstruction(scene.sfm_model_dir)
        observations = sum(p.track.length() for p in recon.points3D.values())
        cores = available_cores()
        times: dict[int, list[float]] = {1: [], cores: []}
        digests: dict[int, set[str]] = {1: set(), cores: set()}
        for _ in range(args.repeat):
            for threads in times:
                seconds, digest = adjust(scene.sfm_model_dir, work / f"ba{threads}", threads)
                times[threads].append(seconds)
                digests[threads].add(digest)
        one, many = statistics.median(times[1]), statistics.median(times[cores])
        print(
            f"orbit at {args.fps:g} FPS: {recon.num_reg_images()} images, {observations} observations "
            f"({2 * observations} residuals)"
        )
        print(f"  1 thread : {one:6.2f} s, {len(digests[1])} distinct model(s) in {args.repeat} runs")
        print(f"  {cores} threads: {many:6.2f} s, {len(digests[cores])} distinct model(s) in {args.repeat} runs")
        print(f"  ratio 1 thread / {cores} threads: {one / many:.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
