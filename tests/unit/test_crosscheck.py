"""d2p-data crosscheck (issue 31 part 3): two reconstructions compared pair by pair, the flag
rule, the refusals, and (slow) the whole command on the orbit demo with ALIKED + LightGlue."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from test_pose_sigmas import _noisy_adjusted, _scene

from d2p_data import crosscheck
from d2p_data.io import colmap
from d2p_data.scene import SceneDir


def _second_scene(root, model) -> SceneDir:
    """A second scene folder as crosscheck leaves it: a gated model and its frames index."""
    second = SceneDir(root)
    second.gated_model_dir.mkdir(parents=True)
    colmap.write_model(model, second.gated_model_dir)
    names = sorted(model.image(i).name for i in model.reg_image_ids())
    second.frames_index_path.write_text(json.dumps({"kept": [{"name": n, "source_name": n} for n in names]}))
    return second


def _pairs_record(model, pairs) -> dict:
    sigmas = colmap.published_pair_sigmas(model, pairs).pairs
    return {
        "pairs": [
            {
                "image1": a,
                "image2": b,
                "rotation_sigma_deg": sigmas[(a, b)].rotation_deg,
                "translation_sigma_deg": sigmas[(a, b)].translation_deg,
            }
            for a, b in pairs
        ]
    }


def test_two_agreeing_models_flag_nothing_and_a_turned_frame_is_flagged(tmp_path):
    import pycolmap

    exact = _scene(12, 300, 11)
    published, other = _noisy_adjusted(exact, 1), _noisy_adjusted(exact, 2)
    names = sorted(published.image(i).name for i in published.reg_image_ids())
    pairs = [(a, b) for k, a in enumerate(names) for b in names[k + 1 : k + 4]]
    record = crosscheck.compare(
        SceneDir(tmp_path / "p"),
        published,
        _pairs_record(published, pairs),
        _second_scene(tmp_path / "s1", other),
        "sift",
        "gate",
        "done",
        None,
    )
    s = record["summary"]
    assert s["pairs_checked"] == len(pairs) and s["pairs_flagged"] == 0, s
    assert s["median_rotation_diff_deg"] < 0.2 and s["images_registered_by_both"] == 12
    # one frame of the second model turned by 2 deg: every pair with it differs, and is flagged
    turned = pycolmap.Reconstruction(other)
    image = turned.find_image_with_name(names[5])
    R = pycolmap.Rotation3d(np.array([0.0, np.radians(2.0), 0.0]))
    pose = image.cam_from_world()
    turned.frame(image.frame_id).rig_from_world = pycolmap.Rigid3d(R * pose.rotation, R * pose.translation)
    record = crosscheck.compare(
        SceneDir(tmp_path / "p"),
        published,
        _pairs_record(published, pairs),
        _second_scene(tmp_path / "s2", turned),
        "sift",
        "gate",
        "done",
        None,
    )
    flagged = {(p["image1"], p["image2"]) for p in record["pairs"] if p["flagged"]}
    assert flagged == {p for p in pairs if names[5] in p}, flagged
    worst = max(record["images"], key=lambda r: r["rotation_diff_deg"])
    assert worst["name"] == names[5] and worst["rotation_diff_deg"] > 1.0


def test_what_both_assumed_is_varied_on_the_published_model():
    """Issue 38 item 7: a principal point held at the centre by the reference shows in the variant
    that frees it, which no agreement between two pipelines that both held it could show."""
    from test_principal_point import _offset_scene

    exact, model = _offset_scene(16, 600, 8, offset=(12.0, -9.0))
    names = sorted(model.image(i).name for i in model.reg_image_ids())
    pairs = [(a, b) for k, a in enumerate(names) for b in names[k + 1 :]][:40]
    held = {"gate": {"principal_point": {"refined": False}}}
    rows = crosscheck.sensitivity(model, pairs, held)
    assert [r["assumption"] for r in rows][0] == "principal point free"
    moved = rows[0]["median_rotation_diff_deg"]
    from d2p_data.compare import relative_pose_errors

    error, _ = relative_pose_errors(colmap.world_from_cam_poses(model), colmap.world_from_cam_poses(exact), pairs)
    print(
        f"principal point 15 px off: the free variant moves the pairs by {moved:.3f} deg, the reference's error "
        f"{np.median(error):.3f} deg"
    )
    assert moved > 0.5 * np.median(error)  # the sensitivity sees the bias the reference carries
    refined = {"gate": {"principal_point": {"refined": True}}}
    assert crosscheck.sensitivity(model, pairs, refined)[0]["assumption"] == "principal point held at the image centre"


def test_the_flag_needs_both_three_sigma_and_half_a_degree():
    assert crosscheck.flag(0.6, 0.1) and not crosscheck.flag(0.4, 0.01) and not crosscheck.flag(0.9, 0.35)
    assert crosscheck.other_backend({"feature_backend": "sift"}) == "aliked_lightglue"
    assert crosscheck.other_backend({"feature_backend": "aliked_lightglue"}) == "sift"
    assert (
        crosscheck.preset_for("sift", "x") == "statues"
        and crosscheck.preset_for("aliked_lightglue", "x") == "vegetation"
    )
    assert crosscheck.preset_for("a_backend_no_preset_uses", "trees") == "trees"


def test_a_second_scene_that_stopped_compares_nothing(tmp_path, orbit_scene):
    published = colmap.read_model(orbit_scene.sparse_dir)
    record = crosscheck.compare(
        orbit_scene,
        published,
        json.loads(orbit_scene.pairs_json_path.read_text()),
        SceneDir(tmp_path / "none"),
        "aliked_lightglue",
        "sfm",
        "rejected",
        "too few",
    )
    assert record["summary"]["pairs_checked"] == 0 and record["second_reason"] == "too few"


def test_crosscheck_refuses_a_folder_that_is_not_a_published_scene(tmp_path, cli):
    result = cli("crosscheck", tmp_path)
    assert result.exit_code == 2 and "not a published scene" in result.output


def test_crosscheck_leaves_a_crosscheck_folder_it_did_not_write(orbit_scene, tmp_path, cli):
    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_scene.root, scene.root)
    scene.crosscheck_dir.mkdir()
    (scene.crosscheck_dir / "notes.txt").write_text("mine")
    result = cli("crosscheck", scene.root)
    assert result.exit_code == 2 and "crosscheck folder" in result.output
    assert (scene.crosscheck_dir / "notes.txt").read_text() == "mine"


@pytest.mark.slow
@pytest.mark.realdata
def test_crosscheck_of_the_orbit_with_aliked_lightglue(orbit_scene, tmp_path, cli, learned_models):
    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_scene.root, scene.root)
    result = cli("crosscheck", scene.root, "--json")
    assert result.exit_code == 0, result.output
    record = json.loads(result.output[result.output.index("{") :])
    s = record["summary"]
    print(f"crosscheck orbit: {s}")
    assert record["second_backend"] == "aliked_lightglue" and record["second_status"] == "done"
    assert s["pairs_checked"] >= 0.9 * s["pairs"] and s["median_rotation_diff_deg"] < 0.3
    assert json.loads(scene.crosscheck_path.read_text())["summary"] == s
    assert [a["assumption"].split(" (")[0] for a in record["assumptions"]][1] == "radial distortion left in the images"
    assert all(a["pairs"] == s["pairs"] and a["median_rotation_diff_deg"] >= 0 for a in record["assumptions"])
    page = scene.report_index_path.read_text()
    assert "id='crosscheck'" in page and "What both reconstructions assumed" in page
    again = cli("crosscheck", scene.root, "--json")  # resumed: the second scene's stages are skipped
    assert again.exit_code == 0 and json.loads(again.output[again.output.index("{") :])["summary"] == s
