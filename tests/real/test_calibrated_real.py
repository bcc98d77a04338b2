"""The pseudo-ground truth against real photos whose poses were calibrated without SfM (issue 38):
Strecha's fountain-P11 and Herz-Jesu-P8 (../shared/data/sfm, halved to 1536 px), built with the
statue preset (SIFT) and with ALIKED + LightGlue; and a fisheye model forced on an ordinary lens
(kermit). The bounds are the figures measured when the rules landed (docs/stages.md, "Error
bars") with headroom, not targets tuned to: a scene fitted on is marked as such."""

from __future__ import annotations

import json

import numpy as np
import pytest

from d2p_data.compare import relative_pose_errors
from d2p_data.ground_truth import load_ground_truth
from d2p_data.ingest import ingest
from d2p_data.io import colmap
from d2p_data.manifest import SceneSpec
from d2p_data.pose_uncertainty import sigma_calibration

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

# (scene, category): median relative rotation error bound (deg), least share within 3 sigma
CASES = {
    ("fountain_p11", "statues"): (0.12, 0.9),
    ("herzjesu_p8", "statues"): (0.1, 0.9),
    ("fountain_p11", "vegetation"): (0.35, 0.8),
    ("herzjesu_p8", "vegetation"): (0.3, 0.8),
}


@pytest.mark.parametrize("name,category", sorted(CASES))
def test_a_calibrated_scene_registers_every_image_within_its_error_bars(shared_data, tmp_path, name, category, request):
    if category == "vegetation":  # ALIKED + LightGlue with their real weights, exported once a session
        request.getfixturevalue("learned_models")
    folder = shared_data / "sfm" / name
    spec = SceneSpec(
        name=name, category=category, source=folder / "images", anonymise=False, ground_truth=folder / "gt_poses.json"
    )
    result = ingest(spec, tmp_path, overrides={"sfm": {"num_threads": 2}}, until="pairs")
    assert [o.status for o in result.outcomes] == ["done"] * 6, result.outcomes
    sfm = result.outcomes[1].stats
    total = len(list((folder / "images").iterdir()))
    assert sfm["registered"] == sfm["total"] == total and result.outcomes[2].stats["images_after"] == total
    scene = result.scene
    rows = json.loads(scene.pairs_json_path.read_text())["pairs"]
    pairs = [(r["image1"], r["image2"]) for r in rows]
    est = colmap.world_from_cam_poses(colmap.read_model(scene.sparse_dir))
    rot, trans = relative_pose_errors(est, load_ground_truth(folder / "gt_poses.json", scene), pairs)
    bound, covered = CASES[(name, category)]
    calibration = {
        kind: sigma_calibration(err, np.array([r[f"{kind}_sigma_deg"] for r in rows]), kind)
        for kind, err in (("rotation", rot), ("translation", trans))
    }
    point = json.loads(scene.gate_report_path.read_text())["principal_point"]
    print(
        f"{name} {category}: rotation {np.median(rot):.3f} deg, direction {np.median(trans):.3f} deg; "
        + "; ".join(
            f"{k} within 3 sigma {c['within'][3]:.0%}, factor {c['factor']:.2f}" for k, c in calibration.items()
        )
        + f"; principal point {point['reason']}"
    )
    assert np.median(rot) < bound
    for kind, c in calibration.items():
        assert c["within"][3] >= covered, (kind, c)
        median_sigma = np.median([r[f"{kind}_sigma_deg"] for r in rows])
        assert median_sigma < 1.0  # not vacuous


def test_a_fisheye_model_on_an_ordinary_lens_still_passes(shared_data, tmp_path, cli):
    """Item 5: OPENCV_FISHEYE on kermit's phone-like lens starts at a 120 deg lens's focal length
    (2 of 11 registered before); the rectilinear prior is tried too, and the model published."""
    result = cli(
        "ingest",
        shared_data / "sfm" / "kermit",
        "--out",
        tmp_path,
        "--no-anonymise",
        "--set",
        "sfm.camera_model=OPENCV_FISHEYE",
        "--set",
        "sfm.num_threads=2",
        "--until",
        "gate",
        "--json",
    )
    assert result.exit_code == 0, result.output
    document = json.loads(result.output[result.output.index("{") :])
    stats = {s["stage"]: s["stats"] for s in document["stages"]}
    assert stats["sfm"]["registered"] == stats["sfm"]["total"] == 11
    assert stats["gate"]["passed"] and stats["gate"]["images_after"] >= 10
    record = json.loads((tmp_path / "statues" / "kermit" / "colmap" / "sfm.json").read_text())["mappers"]
    print("kermit OPENCV_FISHEYE attempts:", record)
    assert any(m["focal_prior"] == "rectilinear" for m in record) or record[0]["registered"] == 11
