"""Wall time of `build` with the local executor and with a one-machine Ray cluster, same manifest,
same run, and the per-scene stage times a dataset estimate starts from.

    python benchmarks/build.py [--data ../shared/data] [--cpus 2]

Manifest: the bundled orbit at 0.5 FPS, and kermit and sacre_coeur from <data>/sfm (image
folders; sacre_coeur with a camera per image, its photos come from 10 cameras), none with
people. The local executor builds one scene at a time with every core
(--jobs 1, the default). Ray gets a cluster of --cpus CPUs on this machine, and each scene asks
for its thread count (2 CPUs), so both run the same scenes on the same cores. The Ray wall time
is printed with and without starting the cluster. Goal: Ray within 1.1x of local. Needs
pip install -e '.[ray]'.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def manifest(folder: Path, data: Path) -> Path:
    shutil.copy(REPO / "examples" / "orbit" / "orbit.mp4", folder / "orbit.mp4")
    text = (
        "version: 1\nscenes:\n"
        "  - {name: orbit, category: statues, source: orbit.mp4, anonymise: false, options: {frames: {fps: 0.5}}}\n"
        f"  - {{name: kermit, category: statues, source: {data / 'sfm' / 'kermit'}, anonymise: false}}\n"
        f"  - "
        f"{{name: sacre_coeur, category: statues, source: {data / 'sfm' / 'sacre_coeur' / 'images'}, "
        "anonymise: false,\n"
        "     options: {sfm: {camera_mode: per_image}}}\n"
    )
    path = folder / "scene_manifest.yaml"
    path.write_text(text)
    return path


def stage_times(out: Path) -> dict[str, dict[str, float]]:
    times = {}
    for state in sorted(out.glob("*/*/state.json")):
        stages = json.loads(state.read_text())["stages"]
        times[state.parent.name] = {name: entry.get("seconds", 0.0) for name, entry in stages.items()}
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--cpus", type=int, default=2)
    args = parser.parse_args()
    import ray

    from d2p_data.build import build_dataset
    from d2p_data.manifest import load_manifest

    work = Path(tempfile.mkdtemp(prefix="d2p-bench-build-"))
    try:
        spec = load_manifest(manifest(work, args.data))
        start = time.perf_counter()
        local = build_dataset(spec, work / "local")
        local_s = time.perf_counter() - start
        start = time.perf_counter()
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
        started = time.perf_counter() - start
        try:
            start = time.perf_counter()
            on_ray = build_dataset(spec, work / "ray", executor="ray")
            ray_s = time.perf_counter() - start
        finally:
            ray.shutdown()
        status = {o.scene: o for o in local}
        same = [(a.scene, a.status, a.detail == b.detail) for a, b in zip(local, on_ray)]
        stages_order = ("frames", "sfm", "gate", "undistort", "anonymise", "pairs", "package")
        print(f"{'scene':<14} {'status':<9} " + " ".join(f"{s:>9}" for s in stages_order + ("total",)))
        for name, stages in stage_times(work / "local").items():
            print(
                f"{name:<14} {status[name].status:<9} "
                + " ".join(f"{stages.get(s, 0):8.1f}s" for s in stages_order)
                + f" {sum(stages.values()):8.1f}s"
            )
        print(f"\nsame outcome (package sha256 or reason) on both executors: {same}")
        print(
            f"local executor: {local_s:.1f} s; ray ({args.cpus} CPUs): {ray_s:.1f} s, "
            f"and {started:.1f} s to start the cluster"
        )
        print(
            f"ray / local: {ray_s / local_s:.2f}x without the cluster start, "
            f"{(ray_s + started) / local_s:.2f}x with it (goal <= 1.1x)"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
