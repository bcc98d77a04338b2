"""An action camera's wide mode: a synthetic orbit through an equidistant fisheye lens (122 deg
across, exact poses), reconstructed with a fisheye model, undistorted to a plausible PINHOLE
view and validated; the same footage with RADIAL forced is refused (by sfm or the gate, as the fit
goes), naming the lens."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fisheye_video(tmp_path_factory) -> tuple[Path, Path]:
    from d2p_data.synthetic import OrbitSpec, make_orbit_video

    folder = tmp_path_factory.mktemp("fisheye")
    # 20 frames kept, 18 deg apart on the orbit (3 rendered a second: the render dominates the time)
    spec = OrbitSpec(
        lens="fisheye", focal=300.0, k1=-0.02, duration_s=20.0, fps=3.0, blurred_window=None, blur_fraction=0.0
    )
    make_orbit_video(folder / "fish.mp4", folder / "fish_gt.json", spec)
    return folder / "fish.mp4", folder / "fish_gt.json"


def test_a_fisheye_orbit_is_reconstructed_and_published_plausibly(fisheye_video, tmp_path, cli):
    video, gt = fisheye_video
    result = cli(
        "ingest",
        video,
        "--out",
        tmp_path / "runs",
        "--no-anonymise",
        "--camera-model",
        "RADIAL_FISHEYE",
        "--ground-truth",
        gt,
        "--json",
    )
    assert result.exit_code == 0, result.output
    document = json.loads(result.output[result.output.index("{") :])
    sfm = next(s for s in document["stages"] if s["stage"] == "sfm")["stats"]
    assert sfm["registered"] == sfm["total"]
    truth = document["ground_truth"]
    print(
        f"fisheye: {sfm['registered']}/{sfm['total']} registered, rotation error median "
        f"{truth['rotation_median_deg']:.3f} max {truth['rotation_max_deg']:.3f} deg"
    )
    assert truth["rotation_median_deg"] < 0.1 and truth["rotation_max_deg"] < 0.3
    scene = tmp_path / "runs" / "statues" / "fish"
    meta = json.loads((scene / "scene.json").read_text())
    (camera,) = meta["gate"]["cameras"]
    assert camera["model"] == "RADIAL_FISHEYE" and abs(camera["params"][0] - 300.0) < 3.0
    assert 0.8 <= camera["check"]["undistorted_area_ratio"] <= 1.25 and camera["check"]["plausible"]
    assert cli("validate", scene).exit_code == 0


def test_radial_forced_on_a_fisheye_is_refused_naming_the_lens(fisheye_video, tmp_path, cli):
    video, gt = fisheye_video
    # With the statue preset's pairs the gate refits RADIAL to SIMPLE_RADIAL, which folds over;
    # it used to go on to SIMPLE_PINHOLE (a 130 deg pinhole that passed at 0.93 px), and now
    # stops there: the family's last model with distortion.
    result = cli(
        "ingest", video, "--out", tmp_path / "runs", "--no-anonymise", "--camera-model", "RADIAL", "--ground-truth", gt
    )
    assert result.exit_code == 4, result.output
    line = next(line for line in result.output.splitlines() if line.startswith("error:"))
    # refused by sfm (too few frames register) or by the gate (over 1 px), naming the lens either way
    assert (
        ("rejected at gate" in line or "rejected at sfm" in line) and "fisheye" in line and "RADIAL_FISHEYE" in line
    ), line
    assert "internal error" not in result.output
