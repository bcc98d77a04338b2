"""What a dataset-size build needs beyond one scene: an ETA from finished scenes, a progress
line per scene, each stage's own time and peak memory, and the synthetic inputs of
benchmarks/dataset.py (phone-like videos with exact poses, exact depth)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from d2p_data import resources, synthetic, synthetic_scenes
from d2p_data.build.progress import BuildProgress, estimate_remaining
from d2p_data.build.scene import SceneOutcome
from d2p_data.log import format_duration
from d2p_data.manifest import SceneSpec
from d2p_data.scene import SceneDir
from d2p_data.state import SceneState, stage_costs


def test_eta_takes_each_category_at_its_own_pace():
    finished = [("statues", 600.0), ("statues", 400.0), ("vegetation", 100.0)]
    assert estimate_remaining(finished, ["statues", "vegetation", "vegetation"], 1) == 500 + 100 + 100
    # a category not seen yet is taken at the mean of every finished scene
    assert estimate_remaining(finished, ["indoor"], 1) == pytest.approx(1100 / 3)
    assert estimate_remaining(finished, ["statues", "statues"], 2) == 500
    assert estimate_remaining([], ["statues"], 1) is None


def test_durations_read_as_a_person_plans():
    assert format_duration(42) == "42 s"
    assert format_duration(725) == "12 min"
    assert format_duration(3 * 3600 + 1800) == "3.5 h"


def test_stage_costs_skip_what_did_not_finish(tmp_path):
    state = SceneState(
        SceneDir(tmp_path),
        {
            "frames": {"status": "done", "seconds": 2.5, "peak_rss_mb": 120.0},
            "sfm": {"status": "rejected", "seconds": 7.0},
            "gate": {"status": "running"},
            "undistort": {"status": "failed", "seconds": 1.0},
        },
    )
    costs = stage_costs(state)
    assert list(costs) == ["frames", "sfm"]
    assert costs["frames"].peak_rss_mb == 120.0 and costs["sfm"].peak_rss_mb is None


def test_a_stage_peak_is_its_own_not_the_process_high_water_mark():
    if not resources.reset_peak():
        pytest.skip("this platform cannot reset the peak-memory mark (Linux /proc/self/clear_refs)")
    big = np.ones(300 * 2**20 // 8)  # 300 MiB, touched
    after_big = resources.peak_rss_mb()
    del big
    assert resources.reset_peak()
    small = resources.peak_rss_mb()
    assert after_big - small > 250, (after_big, small)


def test_build_progress_prints_a_line_per_scene_with_stage_times_and_an_eta(tmp_path, caplog):
    specs = [
        SceneSpec(name=n, category=c, source=tmp_path)
        for n, c in (("a", "statues"), ("b", "statues"), ("c", "vegetation"))
    ]
    scene = SceneDir.create(tmp_path, "statues", "a")
    scene.root.mkdir(parents=True)
    SceneState(
        scene, {"frames": {"status": "done", "seconds": 30.0}, "sfm": {"status": "done", "seconds": 570.0}}
    ).save()
    with caplog.at_level(logging.INFO, logger="d2p_data"):
        with BuildProgress(specs, tmp_path) as progress:
            progress.started(specs[0])
            progress.finished(SceneOutcome("a", "statues", "done", "package", "", 600.0))
            progress.finished(SceneOutcome("b", "statues", "failed", "-", "bad", 0.0))
    lines = [r.getMessage() for r in caplog.records]
    assert "build: statues/a started (1 of 3)" in lines
    assert "build: statues/a done in 10 min (frames 30 s, sfm 10 min); about 20 min left" in lines
    # a scene that failed before any work tells nothing about the time of the others
    assert any(line.startswith("build: statues/b failed in 0 s (bad); about 10 min left") for line in lines)


def test_exact_depth_of_a_plane_facing_the_camera():
    """A camera 3 m above the ground looking straight down sees z-depth 3 at every pixel."""
    R = np.diag([1.0, -1.0, -1.0])  # x right, y down in the image, z down to the ground
    centre = np.array([10.0, 10.0, 3.0])  # beside the statue, inside the bounded ground
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = synthetic.render_depth(R, -R @ centre, K, (64, 48))
    assert depth.shape == (48, 64)
    np.testing.assert_allclose(depth, 3.0, rtol=1e-9)


def test_depth_and_image_see_the_same_surfaces():
    """Where the image shows sky, the depth is 0; where it shows the scene, positive."""
    spec = synthetic.OrbitSpec(width=160, height=120, focal=140.0, k1=0.0)
    R, t = synthetic.orbit_pose(spec, 3.0)
    image = synthetic.render(spec, R, t, synthetic._Noise(0), synthetic._undistorted_rays(spec))
    K = np.array([[140.0, 0, 80], [0, 140.0, 60], [0, 0, 1]])
    depth = synthetic.render_depth(R, t, K, (160, 120))
    sky_colour = (image.astype(int) - np.array([0.6, 0.8, 0.95]) * 255 * 0.9).__abs__().max(axis=2) < 30
    assert (depth == 0).mean() > 0.2 and (depth > 0).mean() > 0.4
    assert (depth[sky_colour] == 0).mean() > 0.95


def test_walkers_are_there_only_on_their_way():
    board = np.zeros((20, 10, 3), np.uint8)
    walker = synthetic_scenes.Walker(board, (4.0, -2.0), (4.0, 2.0), 2.0, 4.0)
    assert walker.at(1.9) is None and walker.at(4.1) is None
    assert walker.at(3.0).centre == (4.0, 0.0, 0.0)
    assert synthetic_scenes.pictures_at((), (walker,), 5.0) == ()


def test_phone_video_keeps_one_exactly_posed_frame_a_second(tmp_path, cli):
    spec = synthetic_scenes.PhoneVideoSpec(
        synthetic.OrbitSpec(width=320, height=180, focal=280.0, duration_s=5.0), codec="libx265"
    )
    gt = synthetic_scenes.make_phone_video(
        tmp_path / "v.mp4", tmp_path / "gt.json", spec, synthetic_scenes.foliage_pictures(0, count=4)
    )
    assert [f["time_s"] for f in gt["frames"]] == [0.5, 1.5, 2.5, 3.5, 4.5]
    result = cli("frames", tmp_path / "v.mp4", "--out", tmp_path / "scene")
    assert result.exit_code == 0, result.output
    index = json.loads((tmp_path / "scene" / "frames.json").read_text())
    assert index["decoded"] == 150
    assert [k["source_frame"] for k in index["kept"]] == [15, 45, 75, 105, 135]
    assert [k["time_s"] for k in index["kept"]] == [0.5, 1.5, 2.5, 3.5, 4.5]


def test_the_gpu_path_is_taken_only_where_it_exists_and_is_named():
    """SIFT on CUDA with a CUDA build of pycolmap, the learned backend on onnxruntime's CUDA
    provider where it has one; otherwise the CPU, and the record says which ran."""
    import onnxruntime as ort
    import pycolmap

    from d2p_data.backends.onnx_session import device_in_use
    from d2p_data.io import colmap

    assert colmap.sift_device() == ("cuda" if getattr(pycolmap, "has_cuda", False) else "cpu")
    has_cuda = "CUDAExecutionProvider" in ort.get_available_providers()
    assert device_in_use(("CUDAExecutionProvider", "CPUExecutionProvider")) == ("cuda" if has_cuda else "cpu")
    assert device_in_use(("CPUExecutionProvider",)) == "cpu"
