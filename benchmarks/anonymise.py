"""Seconds per megapixel of each anonymise backend and of the stage's combinations, same images,
same run, and what the default's targeted large pass costs in recall.

    python benchmarks/anonymise.py [--data ../shared/data] [--repeat 3]

Images: every photo in <data>/people (0.26-0.91 MP) and two frames of each shared video
(`video/sample-5s.mp4`, 1080p; `video/vtest.avi`, 768x576 with pedestrians). After one warm-up
call per case: CenterFace at full resolution and at most 1280 px long (`face_max_size: 1280`),
YOLOv5s-seg at 640 and at 1280, the default (faces at full resolution, persons at 640 with the
1280 pass on tiles only) and the previous default (the 1280 pass over the whole image,
`zoom_pass: full`). Reported per image set: the
median seconds per megapixel and the ratio to one YOLOv5s-seg pass at 640 (the goal for the
default is at most 2x). Recall of the default against `zoom_pass: full`: the share of the full
pass's masked pixels the default masks too, per image (worst and mean), and the IoU of both
with easy-anon's reference mask of the quidditch photo. Models come from the registry
(d2p-data models fetch / export first).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import d2p_data  # noqa: E402,F401  (loads zlib before pycolmap)
from d2p_data.io.video import sample_frames  # noqa: E402
from d2p_data.stages.anonymise import AnonymiseOptions, Detectors, anonymise_image  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    import cv2

    photos = [cv2.imread(str(p)) for p in sorted((args.data / "people").glob("*.jpg"))]
    if not photos:
        raise SystemExit(f"no photos in {args.data / 'people'}")
    sets = {"people photos": photos,
            "video frames": sample_frames(args.data / "video" / "sample-5s.mp4", 2)
            + sample_frames(args.data / "video" / "vtest.avi", 2)}
    opts = AnonymiseOptions()
    full = replace(opts, zoom_pass="full")
    det, det_full = Detectors(opts), Detectors(full)
    det_small_faces = Detectors(replace(opts, face_max_size=1280))
    cases = {
        "faces (CenterFace, full res)": lambda bgr: det_full.faces.detect(np.ascontiguousarray(bgr[..., ::-1]), opts.face_threshold),
        "faces (CenterFace, <= 1280)": lambda bgr: det_small_faces.faces.detect(np.ascontiguousarray(bgr[..., ::-1]), opts.face_threshold),
        "persons (YOLOv5s-seg @640)": lambda bgr: det.persons.detect(np.ascontiguousarray(bgr[..., ::-1]), 640),
        "persons (YOLOv5s-seg @1280)": lambda bgr: det.persons.detect(np.ascontiguousarray(bgr[..., ::-1]), 1280),
        "default (1280 on tiles)": lambda bgr: anonymise_image(bgr, det, opts),
        "previous default (1280 whole image)": lambda bgr: anonymise_image(bgr, det_full, full),
    }
    for label, images in sets.items():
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
        base = results["persons (YOLOv5s-seg @640)"]
        mp = [b.shape[0] * b.shape[1] / 1e6 for b in images]
        print(f"\n{label}: {len(images)} images, {min(mp):.2f}-{max(mp):.2f} MP, {args.repeat} repeats")
        print(f"{'case':38s} {'s/MP':>7s} {'vs YOLO@640':>12s}")
        for name, value in results.items():
            print(f"{name:38s} {value:7.2f} {value / base:12.2f}")
        shares = []
        for bgr in images:
            mask, _ = anonymise_image(bgr, det, opts)
            reference, _ = anonymise_image(bgr, det_full, full)
            if reference.any():
                shares.append(float((mask & reference).sum() / reference.sum()))
        if shares:
            print(f"recall of the default against the whole-image 1280 pass: worst {min(shares):.3f}, "
                  f"mean {np.mean(shares):.3f} over {len(shares)} images with masks")
    quidditch = args.data / "people" / "quidditch_vancouver.jpg"
    reference = cv2.imread(str(args.data / "people" / "quidditch_vancouver_easyanon_mask.png"), cv2.IMREAD_GRAYSCALE) < 128
    bgr = cv2.imread(str(quidditch))
    for name, (d, o) in {"default": (det, opts), "previous default": (det_full, full)}.items():
        mask, _ = anonymise_image(bgr, d, o)
        print(f"quidditch IoU with easy-anon, {name}: {(mask & reference).sum() / (mask | reference).sum():.3f}")


if __name__ == "__main__":
    main()
