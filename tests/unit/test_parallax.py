"""The parallax rule on rendered scenes with exact poses: a plane seen with parallax is kept,
a camera that only turns or never moves is rejected (d2p_data/stages/sfm/parallax.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from d2p_data import synthetic
from d2p_data.compare import compare_poses
from d2p_data.ingest import ingest
from d2p_data.io import colmap
from d2p_data.manifest import SceneSpec
from d2p_data.stages.sfm import parallax

NUM_FRAMES = 12


def _render(folder: Path, poses: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Render the synthetic scene from each cam_from_world pose into PNGs; returns world_from_cam."""
    import cv2

    spec = synthetic.OrbitSpec(k1=-0.02)
    noise, rays = synthetic._Noise(0), synthetic._undistorted_rays(spec)
    folder.mkdir(parents=True)
    truth = {}
    for k, (R, t) in enumerate(poses):
        name = f"f{k:03d}.png"
        cv2.imwrite(str(folder / name), synthetic.render(spec, R, t, noise, rays))
        truth[name] = (R.T, -R.T @ t)
    return truth


def table_top_orbit() -> list[tuple[np.ndarray, np.ndarray]]:
    """A camera 10 m up circling a small object on a large textured ground, looking down:
    nearly every image pair is explained by a homography of the ground, yet the camera
    travels 3 m around the object."""
    poses = []
    for k in range(NUM_FRAMES):
        a = 2 * np.pi * 0.35 * k / NUM_FRAMES
        poses.append(
            synthetic.look_at(
                np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 10.0]),
                np.array([0.6 * np.cos(a + 2), 0.6 * np.sin(a + 2), 0.0]),
            )
        )
    return poses


def pan() -> list[tuple[np.ndarray, np.ndarray]]:
    """A camera that stays where it is and turns by 90 degrees over the ground."""
    centre = np.array([6.0, 0.0, 2.0])
    poses = []
    for k in range(NUM_FRAMES):
        a = 0.8 * 2 * np.pi * 0.35 * k / NUM_FRAMES
        poses.append(synthetic.look_at(centre, np.array([6.0 - 8 * np.cos(a), 8 * np.sin(a), 0.5])))
    return poses


def _ingest(source: Path, out: Path):
    spec = SceneSpec(name=source.name, category="statues", source=source, anonymise=False)
    return ingest(spec, out, until="gate", overrides={"frames": {"image_format": "png"}, "sfm": {"num_threads": 2}})


@pytest.fixture(scope="module")
def table_top(tmp_path_factory):
    root = tmp_path_factory.mktemp("table_top")
    truth = _render(root / "table_top", table_top_orbit())
    return truth, _ingest(root / "table_top", root / "runs")


def test_a_plane_seen_with_parallax_is_kept(table_top):
    truth, result = table_top
    assert [o.status for o in result.outcomes] == ["done"] * 3, result.outcomes
    summary = json.loads(result.scene.sfm_summary_path.read_text())
    evidence = summary["parallax"]
    configurations = evidence["two_view_configurations"]
    # The failure this reproduces: (nearly) every verified pair is "planar or panoramic" ...
    assert configurations.get("PLANAR_OR_PANORAMIC", 0) >= 0.9 * sum(configurations.values())
    # ... yet the geometry says the camera moved: wide triangulation angles, and a camera that
    # only turns cannot explain the tracks.
    assert evidence["median_triangulation_angle_deg"] > 10
    rotation = evidence["rotation_only_fit"]
    assert not rotation["only_rotates"] and rotation["residual_px_p90"] > 20 * rotation["model_error_px"]
    est = colmap.world_from_cam_poses(colmap.read_model(result.scene.gated_model_dir))
    comparison = compare_poses(est, truth).summary()
    assert comparison["images"] == NUM_FRAMES and comparison["relative_rotation_median_deg"] < 0.2, comparison


def test_a_camera_that_only_turns_is_rejected_at_sfm(tmp_path):
    _render(tmp_path / "pan", pan())
    result = _ingest(tmp_path / "pan", tmp_path / "runs")
    sfm = result.outcomes[1]
    assert sfm.status == "rejected", result.outcomes
    summary = json.loads(result.scene.sfm_summary_path.read_text())
    if summary["registered"]:  # COLMAP poses a pan over a plane with a made-up translation
        rotation = summary["parallax"]["rotation_only_fit"]
        assert rotation["only_rotates"] and rotation["residual_px_p90"] < 3 * rotation["model_error_px"]
        assert "only turns" in sfm.reason
    assert "turn" in sfm.reason


def test_a_camera_that_never_moves_is_rejected_before_matching(tmp_path):
    import cv2

    spec = synthetic.OrbitSpec()
    R, t = synthetic.orbit_pose(spec, 0.0)
    still = synthetic.render(spec, R, t, synthetic._Noise(0), synthetic._undistorted_rays(spec))
    rng = np.random.default_rng(0)
    folder = tmp_path / "tripod"
    folder.mkdir()
    for k in range(10):  # sensor noise and a passer-by, nothing else changes
        frame = np.clip(still.astype(np.int16) + rng.integers(-3, 4, still.shape), 0, 255).astype(np.uint8)
        cv2.rectangle(frame, (40 * k, 300), (40 * k + 30, 380), (20, 20, 200), -1)
        cv2.imwrite(str(folder / f"f{k:03d}.png"), frame)
    result = _ingest(folder, tmp_path / "runs")
    sfm = result.outcomes[1]
    assert sfm.status == "rejected" and "does not move" in sfm.reason, result.outcomes
    summary = json.loads(result.scene.sfm_summary_path.read_text())
    assert summary["frame_motion"]["static"] and summary["registered"] == 0
    assert summary["frame_motion"]["max_median_displacement"] < summary["frame_motion"]["static_limit"]
    assert "sfm: sift features" not in result.scene.stage_log_path("sfm").read_text()


def test_the_early_limit_is_far_below_what_the_angle_rule_accepts():
    # 3 deg seen through a 90-degree lens moves a point by 2.6 % of the long side; the early
    # rule rejects only below a quarter of that.
    limit = parallax.static_limit(3.0)
    assert limit == pytest.approx(0.5 * np.tan(np.radians(3.0)) / 4)
    assert parallax.sample_pairs(5) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
    assert parallax.sample_pairs(1) == []


def test_rotation_fit_tells_a_turn_from_a_move():
    rng = np.random.default_rng(1)
    focal, size = 600.0, np.array([640.0, 480.0])
    points = rng.uniform([-4, -3, 6], [4, 3, 12], (300, 3))

    def project(R, centre):
        cam = (points - centre) @ R.T
        return focal * cam[:, :2] / cam[:, 2:] + size / 2 + rng.normal(0, 0.3, (len(points), 2))

    def rot(angle):
        c, s = np.cos(angle), np.sin(angle)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    turn = [(project(rot(0), np.zeros(3)), project(rot(0.1 * k), np.zeros(3))) for k in range(1, 6)]
    move = [(project(rot(0), np.zeros(3)), project(rot(0.05 * k), np.array([0.4 * k, 0, 0]))) for k in range(1, 6)]
    for pairs, expected in ((turn, True), (move, False)):
        fit = parallax.rotation_fit(pairs, size / 2, float(np.hypot(*size) / 2), 500.0, model_error_px=0.3)
        assert fit.only_rotates is expected, fit
    assert parallax.rotation_fit(turn, size / 2, 400.0, 500.0, 0.3).focal == pytest.approx(focal, rel=0.05)
