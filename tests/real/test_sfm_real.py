"""sfm + gate + undistort on real images and videos from ../shared/data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from d2p_data.compare import rotation_angle_deg
from d2p_data.ingest import ingest
from d2p_data.io import colmap
from d2p_data.manifest import SceneSpec

pytestmark = pytest.mark.realdata


def _ingest(source, out, **overrides):
    # these tests are about SfM; anonymisation has its own tests (test_anonymise*.py)
    spec = SceneSpec(
        name=source.name if source.is_dir() else source.stem, category="statues", source=source, anonymise=False
    )
    return ingest(spec, out, overrides=overrides, until="pairs")


def test_kermit_registers_every_image_under_one_pixel(shared_data, tmp_path):
    result = _ingest(shared_data / "sfm" / "kermit", tmp_path, sfm={"num_threads": 2})
    assert [o.status for o in result.outcomes] == ["done"] * 6, result.outcomes
    sfm, gate = result.outcomes[1].stats, result.outcomes[2].stats
    assert sfm["registered"] == sfm["total"] == 11
    assert gate["passed"] and gate["error_after"] < 1.0 and gate["images_removed"] == 0


def _reference_rotations(folder):
    import h5py

    out = {}
    for path in sorted(folder.glob("calibration_*.h5")):
        with h5py.File(path, "r") as fh:
            out[path.stem.removeprefix("calibration_") + ".jpg"] = np.asarray(fh["R"])
    return out


@pytest.mark.slow
@pytest.mark.parametrize("camera_model", ["auto", "RADIAL"])
def test_sacre_coeur_per_image_has_plausible_cameras_and_reference_rotations(shared_data, tmp_path, camera_model):
    """A camera per photo: the default (auto: SIMPLE_RADIAL) and RADIAL, whose two distortion
    parameters four of the photos cannot constrain (k2 of -36 to -152 before the camera rule:
    mirror balls when undistorted); the gate refits those, and the poses stay as good."""
    pytest.importorskip("h5py")
    from d2p_data import cameras
    from d2p_data.validate import validate_path

    root = shared_data / "sfm" / "sacre_coeur"
    result = _ingest(
        root / "images", tmp_path, sfm={"camera_mode": "per_image", "camera_model": camera_model, "num_threads": 2}
    )
    assert [o.status for o in result.outcomes] == ["done"] * 6, result.outcomes
    assert result.outcomes[1].stats["registered"] == 10
    gate = result.outcomes[2].stats
    assert gate["error_after"] < 1.0
    # COLMAP's multi-threaded mapper sometimes registered 02928139 from ~10 points with a pose
    # 50-60 deg off at sub-pixel error; the gate's min_image_observations rule removes such one.
    assert gate["images_after"] >= 9
    report = json.loads(result.scene.gate_report_path.read_text())
    assert all(c["check"]["plausible"] for c in report["cameras"])
    gated, published = colmap.read_model(result.scene.gated_model_dir), colmap.read_model(result.scene.sparse_dir)
    for image_id in published.reg_image_ids():
        before, after = gated.image(image_id).camera, published.image(image_id).camera
        assert after.width * after.height <= cameras.MAX_AREA_RATIO * before.width * before.height
    if camera_model == "RADIAL":
        refits = [c for step in report["steps"] if step["reason"] == "implausible_camera" for c in step["cameras"]]
        assert refits and all(c["refit_model"] == "SIMPLE_RADIAL" for c in refits)
    recon = colmap.read_model(result.scene.sparse_dir)
    est = {recon.image(i).name: recon.image(i).cam_from_world().rotation.matrix() for i in recon.reg_image_ids()}
    ref = _reference_rotations(root / "reference")
    names = sorted(set(est) & set(ref))
    assert len(names) == gate["images_after"]
    errors = [
        rotation_angle_deg((ref[b] @ ref[a].T).T @ (est[b] @ est[a].T))
        for i, a in enumerate(names)
        for b in names[i + 1 :]
    ]
    median = float(np.median(errors))
    print(
        f"sacre_coeur ({camera_model}): {len(names)} images, relative rotation error median {median:.3f} deg, "
        f"max {max(errors):.3f} deg"
    )
    # Measured: auto 0.076 (max 0.188), RADIAL refit 0.069 (max 0.186); with the implausible
    # cameras it was 0.068 (max 0.196), plain COLMAP 0.16.
    assert median < 0.1
    assert max(errors) < 0.3
    assert all(r.passed for r in validate_path(result.scene.root)), [
        (c.name, c.detail) for r in validate_path(result.scene.root) for c in r.checks if not c.passed
    ]


def test_sacre_coeur_with_one_shared_camera_is_refused_naming_the_sizes(shared_data, tmp_path, cli):
    """Ten photos of ten sizes: refused at once (it used to register 0/10 'because the video pans')."""
    result = cli("ingest", shared_data / "sfm" / "sacre_coeur" / "images", "--out", tmp_path / "runs", "--no-anonymise")
    assert result.exit_code == 2, result.output
    assert "10 different sizes" in result.output and "camera_mode=per_image" in result.output
    assert "parallax" not in result.output and "pans" not in result.output


@pytest.mark.slow  # 70 s: after the incremental mapper finds no initial pair, the global mapper tries too
def test_panning_video_is_rejected_with_a_reason(shared_data, tmp_path, cli):
    out = tmp_path / "runs"
    result = cli("ingest", shared_data / "video" / "sample-5s.mp4", "--out", out, "--set", "sfm.num_threads=2")
    assert result.exit_code == 4, result.output
    assert "scene rejected at sfm" in result.output
    summary = json.loads((out / "statues" / "sample-5s" / "colmap" / "sfm.json").read_text())
    # The camera turns (and moves a little): features move between frames, so the early check
    # lets it through; then either no model has an initial pair with parallax, or a model's
    # tracks are explained by a camera that only turns, or its triangulation angles are small.
    assert not summary["frame_motion"]["static"]
    rejected = summary["rejected"]
    assert "no model" in rejected or "only turns" in rejected or "triangulation angle" in rejected, rejected
    assert "turn" in rejected
    assert rejected in result.output
    assert "Traceback" not in result.output


def test_static_camera_is_rejected_before_matching(shared_data, tmp_path, cli):
    """vtest.avi: a fixed camera over a campus path with pedestrians. Exhaustive matching of its
    80 frames took 714 s before sfm rejected it; the frame check needs seconds."""
    out = tmp_path / "runs"
    result = cli("ingest", shared_data / "video" / "vtest.avi", "--out", out, "--no-anonymise")
    assert result.exit_code == 4, result.output
    assert "the camera does not move" in result.output
    scene = out / "statues" / "vtest"
    summary = json.loads((scene / "colmap" / "sfm.json").read_text())
    motion = summary["frame_motion"]
    assert motion["static"] and motion["matched_pairs"] == motion["pairs"] > 50
    assert motion["max_median_displacement"] < motion["static_limit"] / 5  # far from the edge
    state = json.loads((scene / "state.json").read_text())
    assert state["stages"]["sfm"]["seconds"] < 60


@pytest.mark.slow
def test_lund_forward_motion_is_reconstructed_by_the_global_fallback(shared_data, tmp_path):
    """Plain COLMAP (incremental) registers 3/29 of lund; the global mapper fallback gets all."""
    result = _ingest(shared_data / "sfm" / "lund", tmp_path, sfm={"num_threads": 2})
    assert [o.status for o in result.outcomes] == ["done"] * 6, result.outcomes
    sfm = result.outcomes[1].stats
    assert sfm["mapper"] == "global"
    assert sfm["mappers"].startswith("incremental SIMPLE_RADIAL ") and "global SIMPLE_RADIAL 2" in sfm["mappers"]
    record = json.loads(result.scene.sfm_summary_path.read_text())["mappers"]
    # every attempt until one registers all 29 (the third maps with RADIAL itself), each gated on a copy
    assert [(m["mapper"], m["camera_model"]) for m in record][:2] == [
        ("incremental", "SIMPLE_RADIAL"),
        ("global", "SIMPLE_RADIAL"),
    ]
    (kept,) = [m for m in record if m["kept"]]
    assert kept["mapper"] == "global" and kept["registered"] == sfm["registered"] > record[0]["registered"]
    assert kept["published"] == max(m["published"] for m in record) == result.outcomes[2].stats["images_after"]
    assert sfm["registered"] >= 27 and sfm["total"] == 29
    assert result.outcomes[2].stats["error_after"] < 1.0
    assert sfm["median_triangulation_angle_deg"] > 3.0
