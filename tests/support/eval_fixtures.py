"""A D2P-layout scene with exact geometry for the evaluator: PINHOLE model, pairs, reference
HDF5 matches (true projections + noise + outliers) and depth folders."""

from __future__ import annotations

from pathlib import Path, PureWindowsPath

import numpy as np


def synthetic_eval_scene(
    root: Path, *, seed: int = 2, num_pairs: int = 6, outliers: float = 0.25, noise_px: float = 0.5
) -> dict:
    import h5py
    import pycolmap

    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1,
        num_cameras_per_rig=1,
        num_frames_per_rig=6,
        num_points3D=800,
        camera_width=640,
        camera_height=480,
        camera_model_id=pycolmap.CameraModelId.PINHOLE,
        camera_params=[600.0, 600.0, 320.0, 240.0],
    )
    pycolmap.set_random_seed(seed)
    recon = pycolmap.synthesize_dataset(options)
    scene = root / "statues" / "synth"
    (scene / "sparse").mkdir(parents=True)
    (scene / "images").mkdir()
    recon.write(scene / "sparse")
    rng = np.random.default_rng(seed)
    obs, depth_true = {}, {}
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        (scene / "images" / image.name).write_bytes(b"")  # matches are given: pixels are not read
        pose = image.cam_from_world()
        pts = {}
        depth = np.full((480, 640), np.nan, np.float32)
        for p in image.points2D:
            if p.has_point3D():
                X = pose * recon.point3D(p.point3D_id).xyz
                pts[p.point3D_id] = np.asarray(p.xy, float)
                x, y = int(p.xy[0]), int(p.xy[1])
                if 0 <= x < 640 and 0 <= y < 480:
                    depth[y, x] = X[2]
        obs[image.name] = pts
        depth_true[image.name] = depth
    names = sorted(obs)
    candidates = sorted(
        ((len(set(obs[a]) & set(obs[b])), a, b) for i, a in enumerate(names) for b in names[i + 1 :]), reverse=True
    )[:num_pairs]
    pairs = [(a, b) for _, a, b in candidates]
    (scene / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    matches_path = root / "matches" / "synth_truth.h5"
    matches_path.parent.mkdir()
    with h5py.File(matches_path, "w") as fh:
        for a, b in pairs:
            common = sorted(set(obs[a]) & set(obs[b]))
            m = np.array([np.r_[obs[a][p], obs[b][p]] for p in common])
            m += rng.normal(scale=noise_px, size=m.shape)
            bad = rng.random(len(m)) < outliers
            m[bad, 2:] = rng.uniform([0, 0], [640, 480], size=(int(bad.sum()), 2))
            m = np.clip(m, 0, [639.9, 479.9, 639.9, 479.9])
            fh.create_dataset(f"{PureWindowsPath('images', a)}-{PureWindowsPath('images', b)}", data=m)
    # "good": true depth in its own unit (x 3.7), each map only where a keypoint falls (enough for
    # the floor sampling); "noisy": random depth of the right size.
    good = root / "depth" / "good" / "synth"
    noisy = root / "depth" / "noisy" / "synth"
    good.mkdir(parents=True)
    noisy.mkdir(parents=True)
    for name, depth in depth_true.items():
        stem = Path(name).stem
        filled = np.where(np.isfinite(depth), depth * 3.7, np.nan)
        # keypoints were perturbed by noise: give the 3x3 neighbourhood the same depth
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                shifted = np.roll(np.roll(depth, dy, 0), dx, 1) * 3.7
                filled = np.where(np.isnan(filled), shifted, filled)
        np.save(good / f"{stem}.npy", filled)
        np.save(noisy / f"{stem}.npy", rng.uniform(1, 30, size=depth.shape).astype(np.float32))
    return {
        "dataset": root / "statues",
        "scene": scene,
        "matches": matches_path.parent,
        "pairs": pairs,
        "good": good.parent,
        "noisy": noisy.parent,
    }
