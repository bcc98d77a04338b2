"""A video with exact ground truth for anonymisation: the synthetic orbit with a photographed
statue standing in the scene (static: SfM reconstructs it) and real people pasted into every
frame at moving positions (passers-by: no consistent 3D points)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def person_cutouts(people_dir: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """The quidditch photo's people as (BGR crop, bool mask) from easy-anon's reference mask."""
    import cv2

    image = cv2.imread(str(people_dir / "quidditch_vancouver.jpg"))
    masked = cv2.imread(str(people_dir / "quidditch_vancouver_easyanon_mask.png"), cv2.IMREAD_GRAYSCALE) < 128
    count, labels, stats, _ = cv2.connectedComponentsWithStats(masked.astype(np.uint8))
    cuts = []
    for k in range(1, count):
        x, y, w, h, area = stats[k]
        if area > 3000:
            cuts.append((image[y : y + h, x : x + w].copy(), labels[y : y + h, x : x + w] == k))
    return cuts


def make_people_orbit(folder: Path, people_dir: Path, *, duration_s: float = 24.0) -> dict:
    import cv2

    from d2p_data.synthetic import OrbitSpec, Picture, render_orbit, write_video

    statue = cv2.imread(str(people_dir / "packt_statue.jpg"))
    picture = Picture(statue, centre=(1.3, 2.2, 0.0), width=1.8, facing_deg=60.0)
    spec = OrbitSpec(duration_s=duration_s, fps=2.0, turns=1 / 3, k1=0.0, blur_fraction=0.0, blurred_window=None)
    cuts = person_cutouts(people_dir)
    rng = np.random.default_rng(4)
    frames, truth = [], []
    walkers = [
        {
            "cut": cuts[i % len(cuts)],
            "x": rng.uniform(0.1, 0.8),
            "vx": rng.uniform(-0.04, 0.04),
            "y": 0.35 + 0.1 * i,
            "scale": 0.45 - 0.07 * i,
        }
        for i in range(2)
    ]
    for i, frame in enumerate(render_orbit(spec, (picture,))):
        image = frame.image.copy()
        gt = np.zeros(image.shape[:2], bool)
        for wk in walkers:
            crop, mask = wk["cut"]
            s = wk["scale"] * spec.height / crop.shape[0]
            crop_s = cv2.resize(crop, None, fx=s, fy=s)
            mask_s = cv2.resize(mask.astype(np.uint8), None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST) > 0
            x = int((wk["x"] + wk["vx"] * i) % 0.8 * spec.width)
            y = int(wk["y"] * spec.height)
            h, w = mask_s.shape
            h, w = min(h, spec.height - y), min(w, spec.width - x)
            region = image[y : y + h, x : x + w]
            region[mask_s[:h, :w]] = crop_s[:h, :w][mask_s[:h, :w]]
            gt[y : y + h, x : x + w] |= mask_s[:h, :w]
        frames.append((frame.time_s, image))
        truth.append(gt)
    video = folder / "people_orbit.mp4"
    write_video(video, iter(frames), fps=spec.fps)
    np.savez_compressed(folder / "people_truth.npz", masks=np.array(truth))
    return {"video": video, "truth": np.array(truth), "fps": spec.fps}
