"""Seconds per megapixel of each anonymise backend and of the default combination, same images, same run.

    python benchmarks/anonymise.py [--data ../shared/data] [--repeat 3]

Runs on every photo in <data>/people (0.26-0.91 MP) after one warm-up call per backend:
CenterFace at full resolution, YOLOv5s-seg at 640 and at 1280, and the stage's default
(faces + persons at 640 and 1280, decisions and mask), timed per image and reported as the
median of seconds per megapixel. The last column is each time relative to the default
combination measured in this run. Models come from the registry (d2p-data models fetch /
export first).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import d2p_data  # noqa: E402,F401  (loads zlib before pycolmap)
from d2p_data.stages.anonymise import AnonymiseOptions, Detectors, anonymise_image  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    import cv2

    images = [cv2.imread(str(p)) for p in sorted((args.data / "people").glob("*.jpg"))]
    if not images:
        raise SystemExit(f"no photos in {args.data / 'people'}")
    opts = AnonymiseOptions()
    det = Detectors(opts)
    cases = {
        "faces (CenterFace, full res)": lambda bgr: det.faces.detect(np.ascontiguousarray(bgr[..., ::-1]), opts.face_threshold),
        "persons (YOLOv5s-seg @640)": lambda bgr: det.persons.detect(np.ascontiguousarray(bgr[..., ::-1]), 640),
        "persons (YOLOv5s-seg @1280)": lambda bgr: det.persons.detect(np.ascontiguousarray(bgr[..., ::-1]), 1280),
        "default (faces + persons 640+1280)": lambda bgr: anonymise_image(bgr, det, opts),
    }
    results = {}
    for name, fn in cases.items():
        fn(images[0])
        per_mp = []
        for _ in range(args.repeat):
            for bgr in images:
                start = time.perf_counter()
                fn(bgr)
                per_mp.append((time.perf_counter() - start) / (bgr.shape[0] * bgr.shape[1] / 1e6))
        results[name] = float(np.median(per_mp))
    base = results["default (faces + persons 640+1280)"]
    mp = [b.shape[0] * b.shape[1] / 1e6 for b in images]
    print(f"{len(images)} photos, {min(mp):.2f}-{max(mp):.2f} MP, {args.repeat} repeats")
    print(f"{'backend':38s} {'s/MP':>7s} {'vs default':>11s}")
    for name, value in results.items():
        print(f"{name:38s} {value:7.2f} {value / base:11.2f}")


if __name__ == "__main__":
    main()
