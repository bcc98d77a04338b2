"""sfm stage overhead against bare pycolmap calls, and exhaustive vs sequential matching.

    python benchmarks/sfm.py [--images DIR] [--repeat 2]

1. On a real image set (../shared/data/sfm/kermit by default, or --images DIR) the sfm stage
   (d2p_data.stages.sfm via the runner) against the same pycolmap calls with the same
   options (extract_features, match_exhaustive, incremental_mapping with one mapper thread,
   the stage's default), interleaved in the same run: prints both wall times and the
   overhead ratio (goal <= 1.10).
2. On a 72-frame video scene (the bundled orbit at 2.4 FPS): exhaustive against sequential
   matching (overlap 10, loop closure every 10th frame): sfm wall time, registered frames and
   mean reprojection error of each.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import d2p_data  # noqa: F401  (loads zlib before pycolmap)

REPO = Path(__file__).resolve().parents[1]


def bare_pycolmap(image_dir: Path, names: list[str], work: Path, threads: int) -> float:
    import pycolmap

    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    start = time.perf_counter()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 1600
    extraction.num_threads = threads
    extraction.sift.max_num_features = 8192
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "RADIAL"
    pycolmap.extract_features(work / "database.db", image_dir, image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    pycolmap.match_exhaustive(work / "database.db", matching_options=matching,
                              verification_options=verification, device=pycolmap.Device.cpu)
    pycolmap.set_random_seed(0)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = 1  # the stage maps on one thread (deterministic bundle adjustment)
    mapping.random_seed = 0
    (work / "models").mkdir()
    models = pycolmap.incremental_mapping(work / "database.db", image_dir, work / "models", options=mapping)
    best = max(models.values(), key=lambda r: r.num_reg_images())
    best.write(work / "models" / "0")
    return time.perf_counter() - start


def prepare_scene(source: Path, root: Path, **overrides):
    from d2p_data.manifest import SceneSpec
    from d2p_data.ingest import ingest

    spec = SceneSpec(name="bench", category="statues", source=source)
    return ingest(spec, root, until="frames", overrides=overrides).scene


def stage_time(scene, threads: int, **sfm) -> tuple[float, dict]:
    from d2p_data.ingest import options_from_meta
    from d2p_data.runner import run_stages

    options = options_from_meta(scene, {"sfm": {"num_threads": threads, **sfm}})
    start = time.perf_counter()
    outcome = run_stages(scene, options, select=["sfm"], force=True)[0]
    return time.perf_counter() - start, outcome.stats


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--images", type=Path, default=REPO.parent / "shared" / "data" / "sfm" / "kermit")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--threads", type=int, default=-1)
    args = parser.parse_args()
    if not args.images.is_dir():
        sys.exit(f"no image folder at {args.images}")
    import json

    work = Path(tempfile.mkdtemp())
    try:
        scene = prepare_scene(args.images, work / "scenes")
        names = [r["name"] for r in json.loads(scene.frames_index_path.read_text())["kept"]]
        stage, bare = [], []
        for _ in range(args.repeat):
            bare.append(bare_pycolmap(scene.frames_dir, names, work / "bare", args.threads))
            stage.append(stage_time(scene, args.threads, matching="exhaustive")[0])
        overhead = min(stage) / min(bare)
        print(f"1. {args.images.name} ({len(names)} images): bare pycolmap {min(bare):.2f} s, "
              f"sfm stage {min(stage):.2f} s, overhead ratio {overhead:.3f}")

        orbit = prepare_scene(REPO / "examples" / "orbit" / "orbit.mp4", work / "orbit", frames={"fps": 2.4})
        frames = len(json.loads(orbit.frames_index_path.read_text())["kept"])
        print(f"2. orbit video at 2.4 FPS: {frames} frames")
        for label, sfm in (("exhaustive", {"matching": "exhaustive"}),
                           ("sequential", {"matching": "sequential", "sequential_overlap": 10,
                                           "loop_closure_stride": 10})):
            seconds, stats = stage_time(orbit, args.threads, **sfm)
            print(f"   {label:<10}: {seconds:6.1f} s, registered {stats['registered']}/{stats['total']}, "
                  f"mean reprojection error {stats['mean_reprojection_error']} px")
        print(f"sfm stage / bare pycolmap: {overhead:.3f} (goal <= 1.10)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
