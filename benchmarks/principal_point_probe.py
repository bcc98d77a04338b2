"""Where does a published principal point's error come from? The images' own answer along one
coordinate, and how far that answer can be trusted (issue 46, section 3: measure first).

    python benchmarks/principal_point_probe.py SCENE_DIR [--truth GT_POSES.json] [--axis x|y] [--points 7]

SCENE_DIR is a scene built at least to the gate (benchmarks/pose_sigmas.py leaves its rings
under its --work folder). Printed:

- the gate's record: the published point, its sigma, the images' conditional answer;
- the images' cost along the coordinate (the other held where it was published, the focal
  length and distortion re-adjusted at every point, as the gate does), in units of the
  residual variance: its vertex, the standard deviation its curvature gives (the adjustment's
  model: independent noise per observation), and the cluster-robust ("sandwich") standard
  deviation with the cost split by image and by track. Where the observations of one image or
  of one point share an error (a patch's localisation bias, seen alike from neighbouring views),
  the sandwich is wider than the curvature;
- with --truth (a rendered scene's gt_poses.json, which holds the rendering camera): the same
  line with the focal length and distortion held at the rendering camera's and the other
  coordinate at its true value. Its vertex against the true value is the images' own error:
  no rule placing the point from these images can do better.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def cost_line(model, axis: int, values: np.ndarray, other: float, *, refine: bool, noise: float):
    """The cost along `axis` (absolute offsets from the image centre, px), the other coordinate at
    `other`: (total, by image, by point), each evaluation's costs over the residual variance."""
    from d2p_data.io import colmap

    camera = next(iter(model.cameras.values()))
    at = np.array([camera.principal_point_x - camera.width / 2, camera.principal_point_y - camera.height / 2])
    totals, images, points = [], [], []
    for value in values:
        target = at.copy()
        target[axis], target[1 - axis] = value, other
        moved = colmap.adjusted_at_principal_point(
            model, tuple(float(v) for v in target - at), refine_focal=refine, refine_extra=refine
        )
        by_image = {name: float(np.sum(e**2)) for name, e in colmap.reprojection_errors(moved).items()}
        images.append([by_image[k] / noise for k in sorted(by_image)])
        by_point = colmap.squared_errors_by_point(moved)
        points.append([by_point[k] / noise for k in sorted(by_point)])
        totals.append(sum(by_image.values()) / noise)
    return np.array(totals), np.array(images), np.array(points)


def summary(values: np.ndarray, totals: np.ndarray, clusters: dict[str, np.ndarray]) -> str:
    """Vertex, curvature sigma and the sandwich sigma per clustering of the cost's parabola."""
    a, b, _ = np.polyfit(values, totals, 2)
    if not a > 0:
        return "the cost does not open upwards along this coordinate: no vertex"
    vertex = -b / (2 * a)
    parts = [f"vertex {vertex:+.2f} px, curvature sigma {1 / np.sqrt(a):.2f} px"]
    for name, costs in clusters.items():
        coef = np.polyfit(values, costs, 2)
        scores = 2 * coef[0] * vertex + coef[1]  # each cluster's slope of the cost at the vertex
        parts.append(f"sandwich by {name} {np.sqrt(np.sum(scores**2) / (4 * a * a)):.2f} px ({costs.shape[1]})")
    return ", ".join(parts)


def probe(scene_dir: Path, truth: Path | None, axis: int | None, points: int) -> None:
    from d2p_data.io import colmap
    from d2p_data.scene import SceneDir

    scene = SceneDir(scene_dir)
    record = json.loads(scene.scene_json_path.read_text())["gate"]["principal_point"]
    model = colmap.read_model(scene.gated_model_dir)
    if axis is None:
        seen = [k for k, by in enumerate(record.get("determined_by", [])) if by == "images"]
        axis = seen[0] if seen else 0
    name = "xy"[axis]
    shift = record["shift_px"]
    answer = record.get("conditional_shift_px", shift)[axis]
    sigma = record.get("conditional_sigma_px", record["sigma_px"])[axis]
    print(
        f"{scene.name}: published {name} {shift[axis]:+.2f} +- {record['sigma_px'][axis]:.2f} px; the images' "
        f"answer {answer:+.2f} +- {sigma:.2f} px ({record.get('reason', '')})"
    )
    fit = colmap.principal_point_fit(model, refine_focal=True, refine_extra=True)
    noise = max(fit.residual_sigma_px, 1e-6) ** 2
    values = answer + np.linspace(-2.5, 2.5, points) * max(sigma, 0.5)
    totals, images, tracks = cost_line(model, axis, values, shift[1 - axis], refine=True, noise=noise)
    print(f"  intrinsics re-adjusted: {summary(values, totals, {'image': images, 'track': tracks})}")
    if truth is None:
        return
    camera = json.loads(truth.read_text())["camera"]
    true = colmap.camera_from_record({"camera_id": 1, **camera})
    true_at = [true.principal_point_x - true.width / 2, true.principal_point_y - true.height / 2]
    held = colmap.with_camera(model, camera["model"], camera["params"])
    values = true_at[axis] + np.linspace(-2.5, 2.5, points) * max(sigma, 0.5) + (answer - true_at[axis]) / 2
    totals, images, tracks = cost_line(held, axis, values, true_at[1 - axis], refine=False, noise=noise)
    a, b, _ = np.polyfit(values, totals, 2)
    off = (-b / (2 * a) - true_at[axis]) * np.sqrt(a) if a > 0 else float("nan")
    print(
        f"  focal and distortion held at the rendering camera's, {'yx'[axis]} at its true "
        f"{true_at[1 - axis]:+.2f}: {summary(values, totals, {'image': images, 'track': tracks})}; true "
        f"{name} {true_at[axis]:+.2f} px, the vertex {off:+.1f} curvature sigmas from it"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scene", type=Path)
    parser.add_argument("--truth", type=Path, help="the rendered scene's gt_poses.json (with its camera)")
    parser.add_argument("--axis", choices=("x", "y"), help="default: the first coordinate the images determine")
    parser.add_argument("--points", type=int, default=7, help="points along the coordinate (>= 3)")
    args = parser.parse_args()
    if args.points < 3:
        raise SystemExit("--points must be at least 3 (a parabola)")
    probe(args.scene, args.truth, None if args.axis is None else "xy".index(args.axis), args.points)


if __name__ == "__main__":
    main()
