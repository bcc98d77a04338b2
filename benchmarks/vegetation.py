"""An 80-frame scene end to end (frames, sfm, gate) with ALIKED + LightGlue, per setting.

    python benchmarks/vegetation.py [--source VIDEO_OR_FOLDER] [--frames 80] [--settings NAME ...]

Reports, for each setting of the levers (pair selection, keypoint budget, early stopping), the
wall time of each stage, the pairs LightGlue ran on, registered images and the reprojection
error before and after the gate. The default source is the bundled orbit video sampled to 80
frames (synthetic: there is no 80-frame real vegetation video in ../shared/data; `--source
../shared/data/sfm/lund` runs the 29 real street images). Needs the models in the cache
(`d2p-data models export aliked-n16rot aliked-lightglue-adaptive aliked-lightglue`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import zlib  # noqa: F401  (before pycolmap)
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SETTINGS = {
    # name: sfm options on top of the vegetation preset
    "retrieval-2048": {},  # the vegetation preset: 3 neighbours + 3 look-alike frames each
    "exhaustive-2048": {"matching": "exhaustive"},
    "sequential10-2048": {"matching": "sequential", "sequential_overlap": 10},
    "sequential10-1024": {
        "matching": "sequential",
        "sequential_overlap": 10,
        "aliked_lightglue": {"max_keypoints": 1024},
    },
    "sequential10-1024-fixed": {
        "matching": "sequential",
        "sequential_overlap": 10,
        "aliked_lightglue": {"max_keypoints": 1024, "adaptive": False},
    },
}


def run(source: Path, frames: int, name: str, out: Path) -> dict:
    from d2p_data.ingest import ingest
    from d2p_data.manifest import SceneSpec

    frame_opts = {}
    if source.is_file():
        import av

        with av.open(str(source)) as container:
            stream = container.streams.video[0]
            duration = float(stream.duration * stream.time_base)
        frame_opts = {"fps": frames / duration}
    spec = SceneSpec(name=source.stem, category="vegetation", source=source, anonymise=False)
    start = time.perf_counter()
    result = ingest(
        spec, out, overrides={"frames": frame_opts, "sfm": {"num_threads": 2, **SETTINGS[name]}}, until="gate"
    )
    total = time.perf_counter() - start
    sfm = json.loads(result.scene.sfm_summary_path.read_text()) if result.scene.sfm_summary_path.is_file() else {}
    gate = next((o.stats for o in result.outcomes if o.stage == "gate"), {})
    return {
        "setting": name,
        "seconds": round(total, 1),
        "stages": {o.stage: round(o.seconds, 1) for o in result.outcomes},
        "frames": sfm.get("total"),
        "registered": sfm.get("registered"),
        "error_sfm": sfm.get("mean_reprojection_error"),
        "error_gate": gate.get("error_after"),
        "gate_images": gate.get("images_after"),
        "features": sfm.get("features", {}),
        "status": [o.status for o in result.outcomes],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=REPO / "examples" / "orbit" / "orbit.mp4")
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument(
        "--settings", nargs="+", default=["retrieval-2048", "sequential10-2048"], choices=sorted(SETTINGS)
    )
    args = parser.parse_args()
    print(
        f"{'setting':<24} {'total s':>8} {'sfm s':>7} {'pairs':>6} {'LG s/pair':>9} {'stop':>5} "
        f"{'reg':>7} {'err sfm':>7} {'err gate':>8} {'kept':>5}"
    )
    totals: dict[str, float] = {}
    for name in args.settings:
        with tempfile.TemporaryDirectory() as tmp:
            r = run(args.source, args.frames, name, Path(tmp))
        f = r["features"]
        pairs = f.get("pairs_matched") or 0
        print(
            f"{name:<24} {r['seconds']:8.1f} {r['stages'].get('sfm', 0):7.1f} {pairs:6d} "
            f"{(f.get('match_seconds') or 0) / max(1, pairs):9.2f} {f.get('mean_stop_layer') or 0:5.1f} "
            f"{r['registered']}/{r['frames']:<4} {r['error_sfm'] or 0:7.3f} {r['error_gate'] or 0:8.3f} "
            f"{r['gate_images'] or 0:5d}",
            flush=True,
        )
        print("   ", json.dumps({k: v for k, v in r.items() if k != "features"}), flush=True)
        totals[name] = r["seconds"]
    first = args.settings[0]
    print(f"{first}: frames + sfm + gate in {totals[first]:.0f} s, {totals[first] / 360:.2f} of the 6-minute goal")


if __name__ == "__main__":
    main()
