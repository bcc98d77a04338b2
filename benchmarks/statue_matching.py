"""Statue scenes: does a matching of fewer pairs give exhaustive matching's model? (issue 30)

    python benchmarks/statue_matching.py [--data ../shared/data] [--source PATH ...]
                                         [--setting retrieval:5:5 ...] [--work /tmp/d2p-bench-matching]

For each source (default: every image folder of <data>/sfm, the bundled orbit demo, and the
statue video of benchmarks/dataset.py when it is cached) the frames, sfm and gate stages run
with the statue preset (SIFT, COLMAP's brute-force matcher) once with `exhaustive` matching and
once per setting (`retrieval:N:C`: each frame with its N following frames and the C frames
outside them that share the most mutual nearest neighbours of its SIFT descriptors, the loop
check; `sequential:N:K`: N following frames and every K-th frame). Printed per source and
setting: matched pairs, the sfm stage's seconds, registered frames (and whether they are the
same frames as exhaustive's), and the relative rotation of every pair of frames registered in
both gated models against exhaustive's (median and max, degrees; independent of the gauge),
and where exact poses exist the rotation error of both against them. The rule for making a
setting the statue preset: on every source, the same frames registered and the relative
rotations within 0.05 deg median and 0.2 deg max of exhaustive's.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CACHE = REPO / "benchmarks" / ".cache"


def parse_setting(text: str) -> dict:
    mode, *numbers = text.split(":")
    if mode == "exhaustive":
        return {"matching": "exhaustive"}
    if mode == "retrieval" and len(numbers) == 2:
        return {
            "matching": "retrieval",
            "retrieval_neighbours": int(numbers[0]),
            "retrieval_candidates": int(numbers[1]),
        }
    if mode == "sequential" and len(numbers) == 2:
        return {"matching": "sequential", "sequential_overlap": int(numbers[0]), "loop_closure_stride": int(numbers[1])}
    raise SystemExit(f"not a setting: {text} (exhaustive, retrieval:N:C or sequential:N:K)")


def build(source: Path, name: str, setting: str, work: Path, gt: Path | None, sfm: dict | None) -> dict:
    from d2p_data.ground_truth import ground_truth_summary, latest_model_dir
    from d2p_data.ingest import ingest
    from d2p_data.io import colmap
    from d2p_data.manifest import SceneSpec

    spec = SceneSpec(name=name, category="statues", source=source, anonymise=False, ground_truth=gt)
    overrides = {"sfm": {"num_threads": 2, **(sfm or {}), **parse_setting(setting)}}
    start = time.perf_counter()
    result = ingest(spec, work / setting.replace(":", "_"), overrides=overrides, until="gate")
    seconds = time.perf_counter() - start
    sfm = next((o for o in result.outcomes if o.stage == "sfm"), None)
    folder = latest_model_dir(result.scene)
    poses = colmap.world_from_cam_poses(colmap.read_model(folder)) if folder else {}
    truth = ground_truth_summary(result.scene, gt) if gt else None
    selection = json.loads(result.scene.sfm_summary_path.read_text()).get("pair_selection", {})
    return {
        "setting": setting,
        "seconds": seconds,
        "sfm_s": sfm.seconds if sfm else 0.0,
        "pairs": selection.get("pairs"),
        "registered": set(poses),
        "poses": poses,
        "total": (sfm.stats if sfm else {}).get("total"),
        "status": result.outcomes[-1].status,
        "truth": truth,
    }


def relative_rotation_differences(a: dict, b: dict) -> np.ndarray:
    """Angle (deg) between the relative rotations R_i^T R_j of two models, for every pair of images
    both hold (world_from_cam poses: the gauge cancels); none for fewer than 3 common images."""
    from d2p_data.compare import compare_poses

    try:
        return compare_poses(b, a).relative_rotation_error_deg
    except ValueError:
        return np.array([])


def real_scenes(data: Path) -> list[tuple[str, Path, dict | None]]:
    """The real image folders of <data>/sfm there are: (name, folder, the scene's sfm options;
    sacre_coeur's photos come from 10 cameras)."""
    listed = (
        ("kermit", data / "sfm" / "kermit", None),
        ("lund", data / "sfm" / "lund", None),
        ("sacre_coeur", data / "sfm" / "sacre_coeur" / "images", {"camera_mode": "per_image"}),
        ("fountain_p11", data / "sfm" / "fountain_p11" / "images", None),
        ("herzjesu_p8", data / "sfm" / "herzjesu_p8" / "images", None),
    )
    return [entry for entry in listed if entry[1].is_dir()]


def default_sources(data: Path, video: bool) -> list[tuple[str, Path, Path | None, dict | None]]:
    """(name, source, exact poses or None, sfm options of the scene)."""
    found = [(name, folder, None, sfm) for name, folder, sfm in real_scenes(data)]
    found.append(
        ("orbit", REPO / "examples" / "orbit" / "orbit.mp4", REPO / "examples" / "orbit" / "orbit_gt.json", None)
    )
    statue = CACHE / "dataset_statue_80s.mp4"
    if video and statue.is_file():
        found.append(("statue80", statue, CACHE / "dataset_statue_80s_gt.json", None))
    return found


def prepare_work(work: Path, what: str) -> None:
    """An empty --work folder: a new one, or one an earlier run of a benchmark marked as its own
    (replaced); any other existing path, a folder of yours, is refused and left as it is."""
    from d2p_data.errors import InputError
    from d2p_data.io.fsutil import check_replaceable_dir, mark_owned

    try:
        check_replaceable_dir(work, "benchmark work folder")
    except InputError as exc:
        sys.exit(f"error: {exc.one_line()}")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    mark_owned(work, what)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--source", type=Path, nargs="*", help="sources instead of the default ones (no exact poses)")
    parser.add_argument("--setting", nargs="+", default=["retrieval:5:5"])
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2p-bench-matching"))
    parser.add_argument("--only", nargs="*", help="names of the default sources to run")
    parser.add_argument(
        "--no-video",
        action="store_true",
        help="leave out the 80-frame statue video (benchmarks/dataset.py --compare-with compares it)",
    )
    args = parser.parse_args()
    sources = (
        [(p.stem, p, None, None) for p in args.source] if args.source else default_sources(args.data, not args.no_video)
    )
    if args.only:
        sources = [s for s in sources if s[0] in args.only]
    print(
        f"{'source':<12} {'setting':<16} {'pairs':>6} {'sfm s':>7} {'registered':>10} {'same':>5} "
        f"{'relrot med':>10} {'relrot max':>10} {'rot vs exact':>12}"
    )
    prepare_work(args.work, "benchmarks/statue_matching.py --work")
    verdicts = {}
    for name, source, gt, sfm in sources:
        work = args.work / name
        shutil.rmtree(work, ignore_errors=True)
        reference = build(source, name, "exhaustive", work, gt, sfm)
        for setting in ["exhaustive", *args.setting]:
            run = reference if setting == "exhaustive" else build(source, name, setting, work, gt, sfm)
            diffs = relative_rotation_differences(reference["poses"], run["poses"])
            same = run["registered"] == reference["registered"]
            med = float(np.median(diffs)) if len(diffs) else float("nan")
            worst = float(np.max(diffs)) if len(diffs) else float("nan")
            truth = run["truth"] or {}
            exact = f"{truth['rotation_median_deg']:.3f}" if "rotation_median_deg" in truth else "-"
            print(
                f"{name:<12} {setting:<16} {run['pairs'] or 0:6d} {run['sfm_s']:7.1f} "
                f"{len(run['registered']):>4}/{run['total'] or 0:<5} {'yes' if same else 'NO':>5} "
                f"{med:10.4f} {worst:10.4f} {exact:>12}",
                flush=True,
            )
            if setting != "exhaustive":
                verdicts.setdefault(setting, []).append(same and med <= 0.05 and worst <= 0.2)
        shutil.rmtree(work, ignore_errors=True)
    for setting, ok in verdicts.items():
        print(
            f"{setting}: {'meets' if all(ok) else 'does NOT meet'} the rule on {sum(ok)}/{len(ok)} sources "
            "(same frames, relative rotations within 0.05 deg median, 0.2 deg max of exhaustive)"
        )


if __name__ == "__main__":
    main()
