"""A new feature backend is one module and one registry line (issue 41): a toy backend
(OpenCV's SIFT with a brute-force ratio matcher, written here) is registered, and the sfm
stage, crosscheck and the evaluator's matcher all run through it; nothing else names it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from d2p_data.backends import features
from d2p_data.crosscheck import run_crosscheck
from d2p_data.errors import InputError
from d2p_data.ingest import ingest
from d2p_data.io import colmap
from d2p_data.manifest import SceneSpec
from d2p_data.scene import SceneDir
from d2p_data.stages.sfm import SfmOptions
from d2p_eval.dataset import load_scene
from d2p_eval.matches import check_matcher, compute_matches, matcher_names
from support import REPO

NAME = "toy_opencv_sift"
MAX_FEATURES = 2000


def _detect(path: Path):
    """Keypoints in COLMAP coordinates (the first pixel spans [0, 1)) and float descriptors."""
    import cv2

    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    keypoints, descriptors = cv2.SIFT_create(nfeatures=MAX_FEATURES, contrastThreshold=0.01).detectAndCompute(
        gray, None
    )
    points = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2) + 0.5
    if descriptors is None:
        return points, np.zeros((0, 128), np.float32)
    # unit vectors: the database stores SIFT-type descriptors as COLMAP's (normalised) ones
    return points, descriptors / np.maximum(np.linalg.norm(descriptors, axis=1, keepdims=True), 1e-12)


def _match(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """Mutual nearest neighbours passing Lowe's ratio test, as (index0, index1) rows."""
    if len(d0) < 2 or len(d1) < 2:
        return np.zeros((0, 2), np.int64)
    dist = np.sqrt(np.maximum(2.0 - 2.0 * (d0 @ d1.T), 0.0))  # unit descriptors
    two = np.argpartition(dist, 1, axis=1)[:, :2]
    rows = np.arange(len(d0))
    order = np.argsort(dist[rows[:, None], two], axis=1)
    best = np.take_along_axis(two, order, axis=1)
    ratio = dist[rows, best[:, 0]] < 0.7 * dist[rows, best[:, 1]]
    mutual = np.argmin(dist, axis=0)[best[:, 0]] == rows
    keep = rows[ratio & mutual]
    return np.stack([keep, best[keep, 0]], axis=1).astype(np.int64)


class ToyBackend:
    """The whole backend: what features.FeatureBackend asks of one."""

    name = NAME
    descriptor_bytes = 512
    systematic_deg = 0.04
    crosscheck_partner = "sift"

    def settings(self, sfm_options):
        return None

    def recorded_keypoint_side(self, sfm_options: dict) -> int | None:
        return sfm_options.get("max_image_size")  # found on the full image

    def max_keypoints(self, settings) -> int:
        return MAX_FEATURES

    def device(self, settings) -> str:
        return "cpu"

    def check(self, job) -> None:
        return None

    def check_models(self, settings) -> None:
        return None

    def fingerprint(self, settings) -> dict:
        return {}

    def extract(self, job) -> dict:
        images = colmap.import_images(job.database, job.image_dir, job.names, job.camera)
        # OpenCV's SIFT descriptors: stored with the descriptor type COLMAP knows them by
        colmap.write_features(job.database, {images[n][0]: _detect(job.image_dir / n) for n in job.names}, "sift")
        return {"extractor": NAME}

    def match(self, job, pairs_path) -> dict:
        from d2p_data.io.pair_lists import read_pairs

        images = colmap.database_images(job.database)
        names = list(job.names)
        pairs = read_pairs(pairs_path) if pairs_path else [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
        # detected again rather than read back: the database keeps SIFT-type descriptors as bytes
        found = {n: _detect(job.image_dir / n) for n in names}
        matches = {(images[a][0], images[b][0]): _match(found[a][1], found[b][1]) for a, b in pairs}
        ids = {image_id: name for name, (image_id, _, _) in images.items()}
        colmap.write_matches_and_verify(job.database, matches, ids, job.pairs_to_verify_path)
        return {"pairs_matched": len(pairs)}

    def match_key(self, settings) -> dict:
        return {"version": 1, "max_features": MAX_FEATURES}

    def pair_matches(self, image_dir, pairs, settings, *, work_dir, label, num_threads):
        found = {n: _detect(image_dir / n) for n in sorted({n for pair in pairs for n in pair})}
        out = {}
        for a, b in pairs:
            index = _match(found[a][1], found[b][1])
            out[(a, b)] = np.hstack([found[a][0][index[:, 0]], found[b][0][index[:, 1]]])
        return out


@pytest.fixture()
def toy_backend():
    features.register(NAME, ToyBackend)  # the one registry line
    yield NAME
    features.unregister(NAME)


def test_a_registered_backend_runs_sfm_crosscheck_and_the_evaluator(toy_backend, orbit_scene, tmp_path):
    spec = SceneSpec(name="toy", category="statues", source=REPO / "examples" / "orbit" / "orbit.mp4", anonymise=False)
    overrides = {"frames": {"fps": 0.5}, "sfm": {"feature_backend": NAME}}
    built = ingest(spec, tmp_path / "runs", overrides=overrides, until="gate")
    assert [o.status for o in built.outcomes] == ["done"] * 3, built.outcomes
    sfm = json.loads(built.scene.sfm_summary_path.read_text())
    assert sfm["feature_backend"] == NAME and sfm["registered"] == sfm["total"]

    copy = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_scene.root, copy.root)
    checked = run_crosscheck(copy, backend=NAME)
    record = checked.record
    assert record["second_backend"] == NAME and record["second_status"] == "done", record["second_reason"]
    # a weaker matcher than COLMAP's may leave a frame out: most pairs are compared
    assert record["summary"]["pairs_checked"] >= 0.75 * record["summary"]["pairs"]
    assert record["summary"]["median_rotation_diff_deg"] < 1.0

    assert NAME in matcher_names()
    check_matcher(NAME)
    scene = load_scene(copy.root)
    matches = compute_matches(scene, NAME, tmp_path / "matches")
    # every pair enough for a relative pose (eight points), most of them plenty: the toy's
    # weakest pair moves with the undistorted pixels (18 matches with the point 0.1 px away)
    counts = [len(m) for m in matches.values()]
    assert set(matches) == set(scene.pairs) and min(counts) >= 8 and np.median(counts) >= 20
    again = compute_matches(scene, NAME, tmp_path / "matches")  # the cache, under the backend's key
    assert all(np.array_equal(matches[p], again[p]) for p in scene.pairs)


def test_an_unregistered_backend_is_refused_naming_the_registered_ones():
    with pytest.raises(ValueError, match="expected one of 'aliked_lightglue', 'sift'"):
        SfmOptions(feature_backend="toy_never_registered")
    with pytest.raises(InputError, match="unknown matcher"):
        check_matcher("toy_never_registered")
    with pytest.raises(ValueError, match="registered already"):
        features.register("sift", features.REGISTRY["sift"])
