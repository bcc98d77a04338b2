"""Seconds per megapixel of each anonymise backend and of the stage's combinations, same images,
same run, and what the default's targeted zoom pass costs in recall.

    python benchmarks/anonymise.py [--data ../shared/data] [--repeat 3] [--frames 2]

Images: every photo in <data>/people (0.26-0.91 MP) and two frames of each shared video
(`video/sample-5s.mp4`, 1080p; `video/vtest.avi`, 768x576 with pedestrians; `--frames 6`: six,
the set docs/anonymise.md checks recall on beyond the judged one). After one warm-up
call per case, every case in turn on each image: CenterFace at full resolution and at 640 px
long, YOLOv5s-seg at 640 and at 1280, the default (faces at 640 px, persons at 640, the zoom
pass with persons at 1280 and faces at full resolution on the tiles that need it), the default
with faces at full resolution everywhere (`face_max_size: 0`, the previous default), the
default without its zoom pass (`person_sizes: [640]`: what it loses), the zoom windows, the
default timed a second time (the run's spread), and the reference (`zoom_pass: full`,
`face_max_size: 0`: every pass over the whole image). Reported per image set: the median
seconds per megapixel with its ratio to one YOLOv5s-seg pass at 640, and the whole set's ratio
(the seconds all its images take, the median over the repeats): the judged figure, goal at
most 2x.
Recall of the default against the reference, per image: the share of the reference's masked
pixels, of each reference person's mask (worst person) and of the reference's faces (a face
counts when 90 % of its ellipse is masked); and the IoU of both with easy-anon's reference
mask of the quidditch photo. Models come from weights/cache.py (d2p-data models fetch /
export first).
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
from d2p_data.stages.anonymise import AnonymiseOptions
from d2p_data.stages.anonymise.detection import Detectors, anonymise_image  # noqa: E402

NO_ZOOM = "no zoom pass (persons 640 only)"  # what fits the 2x goal: the config and its row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--frames", type=int, default=2, help="frames sampled from each video (the judged set: 2)")
    args = parser.parse_args()
    import cv2

    photos = [cv2.imread(str(p)) for p in sorted((args.data / "people").glob("*.jpg"))]
    if not photos:
        raise SystemExit(f"no photos in {args.data / 'people'}")
    videos = ("sample-5s.mp4", "vtest.avi")
    frames = {video: sample_frames(args.data / "video" / video, args.frames) for video in videos}
    sets = {"people photos": photos, "video frames": [f for v in frames.values() for f in v]}
    names = {
        "people photos": [p.name for p in sorted((args.data / "people").glob("*.jpg"))],
        "video frames": [f"{v} #{k}" for v, fs in frames.items() for k in range(len(fs))],
    }
    opts = AnonymiseOptions()
    configs = {
        "default": opts,
        "faces at full resolution": replace(opts, face_max_size=0),
        NO_ZOOM: replace(opts, person_sizes=(640,)),
        "zoom windows (zoom_pass: windows)": replace(opts, zoom_pass="windows"),
        "the default again (the run's noise)": replace(opts, zoom_pass="tiles"),
        "reference (every pass whole)": replace(opts, zoom_pass="full", face_max_size=0),
    }
    detectors = {name: Detectors(o) for name, o in configs.items()}
    faces, persons = detectors["default"].faces, detectors["default"].persons

    def rgb_of(bgr):
        return np.ascontiguousarray(bgr[..., ::-1])

    cases = {
        "faces (CenterFace, full res)": lambda bgr: faces.detect(rgb_of(bgr), opts.face_threshold),
        "faces (CenterFace, 640)": lambda bgr: faces.detect(
            rgb_of(bgr), opts.face_threshold, scale=640 / max(bgr.shape[:2])
        ),
        "persons (YOLOv5s-seg @640)": lambda bgr: persons.detect(rgb_of(bgr), 640),
        "persons (YOLOv5s-seg @1280)": lambda bgr: persons.detect(rgb_of(bgr), 1280),
    }
    cases.update(
        {name: (lambda bgr, d=detectors[name], o=o: anonymise_image(bgr, d, o)) for name, o in configs.items()}
    )
    judged: dict[str, float] = {}
    for label, images in sets.items():
        results = timed(cases, images, args.repeat)
        base, base_set = results["persons (YOLOv5s-seg @640)"]
        mp = [b.shape[0] * b.shape[1] / 1e6 for b in images]
        print(f"\n{label}: {len(images)} images, {min(mp):.2f}-{max(mp):.2f} MP, {args.repeat} repeats")
        print(f"{'case':38s} {'s/MP':>7s} {'vs YOLO@640':>12s} {'whole set':>10s}")
        for name, (value, whole) in results.items():
            print(f"{name:38s} {value:7.2f} {value / base:12.2f} {whole / base_set:9.2f}x")
        judged[label] = results["default"][1] / base_set
        ratio = {name: whole / base_set for name, (_, whole) in results.items()}
        print("recall of the default against the reference, per image:")
        print(f"{'image':24s} {'masked':>7s} {'ref':>7s} {'pixels':>7s} {'persons':>8s} {'faces':>7s}")
        variants = [n for n in configs if n != "reference (every pass whole)"]
        shares: dict[str, list] = {n: [] for n in variants}
        for k, bgr in enumerate(images):
            reference, regions = anonymise_image(
                bgr, detectors["reference (every pass whole)"], configs["reference (every pass whole)"]
            )
            for n in variants:
                mask, _ = anonymise_image(bgr, detectors[n], configs[n])
                shares[n].append(coverage(mask, reference, regions))
                if n == "default":
                    print(
                        f"{names[label][k][:24]:24s} {mask.mean():7.3f} {reference.mean():7.3f} "
                        + " ".join(f"{v:>7s}" for v in recall(mask, reference, regions))
                    )
        print("recall against the reference, every variant (worst / mean reference pixels, worst person, faces):")
        for n in variants:
            pixels = [p for p, _, _, _ in shares[n] if p is not None]
            people = [q for _, q, _, _ in shares[n] if q is not None]
            found, total = sum(f for _, _, f, _ in shares[n]), sum(t for _, _, _, t in shares[n])
            print(
                f"  {n:38s} {ratio[n]:5.2f}x  pixels {min(pixels):.3f} / {np.mean(pixels):.3f}, "
                f"person {min(people) if people else float('nan'):.3f}, faces {found}/{total}"
            )
    quidditch = args.data / "people" / "quidditch_vancouver.jpg"
    reference = (
        cv2.imread(str(args.data / "people" / "quidditch_vancouver_easyanon_mask.png"), cv2.IMREAD_GRAYSCALE) < 128
    )
    bgr = cv2.imread(str(quidditch))
    for name, o in configs.items():
        mask, _ = anonymise_image(bgr, detectors[name], o)
        print(f"quidditch IoU with easy-anon, {name}: {(mask & reference).sum() / (mask | reference).sum():.3f}")
    print(
        "default / one YOLOv5s-seg pass at 640, the whole set's seconds (goal <= 2): "
        + ", ".join(f"{label} {ratio:.2f}x" for label, ratio in judged.items())
    )


def timed(cases: dict, images: list[np.ndarray], repeat: int) -> dict[str, tuple[float, float]]:
    """Per case, (the median over the images and repeats of seconds per megapixel, the median
    over the repeats of the whole set's seconds per megapixel). The cases run in turn on each
    image (after one warm-up call each), so a change of the machine's load during the run
    weighs on every case alike, the baseline included; timed one case after another, the same
    configuration measured twice differed by 1.5x on a shared machine. The whole set's figure is
    what anonymising those images costs; the per-image median of a set where some images need
    the zoom pass and some do not falls between the two groups (the same configuration twice:
    2.16x and 2.61x)."""
    for fn in cases.values():
        fn(images[0])
    per_mp: dict[str, list[float]] = {name: [] for name in cases}
    whole: dict[str, list[float]] = {name: [] for name in cases}
    megapixels = sum(bgr.shape[0] * bgr.shape[1] for bgr in images) / 1e6
    for _ in range(repeat):
        seconds = dict.fromkeys(cases, 0.0)
        for bgr in images:
            for name, fn in cases.items():
                start = time.perf_counter()
                fn(bgr)
                took = time.perf_counter() - start
                seconds[name] += took
                per_mp[name].append(took / (bgr.shape[0] * bgr.shape[1] / 1e6))
        for name in cases:
            whole[name].append(seconds[name] / megapixels)
    return {name: (float(np.median(per_mp[name])), float(np.median(whole[name]))) for name in cases}


def coverage(mask: np.ndarray, reference: np.ndarray, regions) -> tuple:
    """(share of the reference's masked pixels, of its worst-covered person, faces covered, faces):
    recall()'s figures as numbers (None where the reference has none)."""
    pixels = float((mask & reference).sum() / reference.sum()) if reference.any() else None
    persons = [mask[r.box[1] : r.box[3], r.box[0] : r.box[2]][r.mask].mean() for r in regions if r.kind == "person"]
    faces = [r for r in regions if r.kind == "face" and r.model == "centerface"]
    covered = sum(mask[r.box[1] : r.box[3], r.box[0] : r.box[2]][r.mask].mean() >= 0.9 for r in faces)
    return pixels, (float(min(persons)) if persons else None), int(covered), len(faces)


def recall(mask: np.ndarray, reference: np.ndarray, regions) -> list[str]:
    """Shares of the reference the mask covers: its masked pixels, its worst-covered person
    mask, and its faces (counted when 90 % of the ellipse is masked), with the counts."""
    out = [f"{(mask & reference).sum() / reference.sum():.3f}" if reference.any() else "-"]
    persons = [r for r in regions if r.kind == "person"]
    shares = []
    for r in persons:
        x1, y1, x2, y2 = r.box
        shares.append(mask[y1:y2, x1:x2][r.mask].mean())
    out.append(f"{min(shares):.3f}" if shares else "-")
    faces = [r for r in regions if r.kind == "face" and r.model == "centerface"]
    covered = sum(mask[r.box[1] : r.box[3], r.box[0] : r.box[2]][r.mask].mean() >= 0.9 for r in faces)
    out.append(f"{covered}/{len(faces)}" if faces else "-")
    return out


if __name__ == "__main__":
    main()
