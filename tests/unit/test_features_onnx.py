"""The learned-feature backend's pre/post-processing, host loops and database writing, against
tiny ONNX graphs with the real I/O signature (tests/support/onnx_fixtures.py): exact checks, no networks."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from d2p_data.backends import aliked_lightglue as al
from d2p_data.backends.lightglue_runner import LightGlueRunner
from d2p_data.errors import InputError, MissingDependencyError
from d2p_data.io import colmap
from support import onnx_fixtures


@pytest.fixture()
def graphs(tmp_path):
    paths = {
        "aliked": tmp_path / "aliked.onnx",
        "lightglue": tmp_path / "lightglue.onnx",
        "bundle": tmp_path / "bundle.zip",
    }
    paths["aliked"].write_bytes(onnx_fixtures.aliked_graph())
    paths["lightglue"].write_bytes(onnx_fixtures.lightglue_graph())
    paths["bundle"].write_bytes(onnx_fixtures.lightglue_bundle())
    return paths


def test_prepare_resizes_to_the_longest_side_and_replicate_pads_to_32():
    rgb = np.zeros((300, 500, 3), np.uint8)
    rgb[-1, :, 0] = 200  # last row
    rgb[:, -1, 1] = 100  # last column
    prep = al.prepare(rgb, 1024)
    assert prep.tensor.shape == (1, 3, 320, 512) and prep.tensor.dtype == np.float32
    assert prep.resized == prep.original == (500, 300)
    assert np.allclose(prep.tensor[0, 0, 300:, :499], 200 / 255)  # bottom padding repeats the last row
    assert np.allclose(prep.tensor[0, 1, :299, 500:], 100 / 255)  # right padding repeats the last column
    small = al.prepare(np.zeros((768, 1024, 3), np.uint8), 512)
    assert small.resized == (512, 384) and small.tensor.shape == (1, 3, 384, 512)


def test_keypoints_come_back_in_colmap_coordinates_of_the_original_image(graphs):
    extractor = al.AlikedExtractor(graphs["aliked"])
    rgb = np.zeros((150, 200, 3), np.uint8)
    rgb[37, 101] = 255  # pixel (row 37, column 101): COLMAP puts its centre at (101.5, 37.5)
    points, descriptors, scores = extractor.extract(rgb, max_side=1024)
    # the padded-corner point lies in the padding (224x160) and the centre point scores 0.05:
    # both are dropped, as COLMAP drops them
    assert np.allclose(points, [[101.5, 37.5]], atol=1e-4)
    assert descriptors[0, :2].tolist() == [101.0, 37.0] and scores.tolist() == pytest.approx([0.9])
    assert extractor.descriptor_dim == 4


def test_keypoints_are_scaled_back_from_the_resized_image(graphs):
    extractor = al.AlikedExtractor(graphs["aliked"])
    rgb = np.zeros((300, 400, 3), np.uint8)
    rgb[74:76, 202:204] = 255  # a 2x2 block spanning [202, 204) x [74, 76): centre (203, 75)
    points, _, _ = extractor.extract(rgb, max_side=200)  # resized to 200x150: the block is pixel (101, 37)
    assert np.allclose(points, [[203.0, 75.0]], atol=1e-4)


def test_a_keypoint_on_the_last_pixel_is_kept_when_there_is_no_padding(graphs):
    extractor = al.AlikedExtractor(graphs["aliked"])
    rgb = np.zeros((192, 256, 3), np.uint8)
    rgb[10, 20] = 255
    points, _, _ = extractor.extract(rgb, min_score=0.5)
    assert np.allclose(points, [[20.5, 10.5], [256.0 - 0.5, 192.0 - 0.5]], atol=1e-4)  # the last pixel's centre


def test_extractor_refuses_a_graph_with_another_signature(graphs, tmp_path):
    with pytest.raises(InputError, match="max_keypoints"):
        al.AlikedExtractor(graphs["lightglue"])


def _keypoint_sets(rng, m=40, n=30):
    kpts0 = rng.random((m, 2)).astype(np.float32) * [600, 400]
    perm = rng.permutation(m)[:n]
    kpts1 = kpts0[perm] + rng.normal(0, 0.01, (n, 2)).astype(np.float32)
    return kpts0, kpts1, perm


def test_fixed_lightglue_returns_mutual_matches_above_the_score_and_checks_sizes(graphs):
    rng = np.random.default_rng(0)
    kpts0, kpts1, perm = _keypoint_sets(rng)
    desc0, desc1 = np.zeros((40, 4), np.float32), np.zeros((30, 4), np.float32)
    runner = LightGlueRunner(graphs["lightglue"])
    result = runner.match(kpts0, kpts1, desc0, desc1, (640, 480), (640, 480), min_score=0.9)
    expected = {(int(i), j) for j, i in enumerate(perm)}  # kpts1[j] is kpts0[perm[j]]
    assert {tuple(m) for m in result.matches.tolist()} == expected
    assert result.stop_layer == 9 and np.all(result.scores > 0.9)
    # (w, h) of the unpadded images reach the graph as [1, 2]: other sizes give it zero scores
    assert len(runner.match(kpts0, kpts1, desc0, desc1, (480, 640), (640, 480)).matches) == 0
    # fewer than two keypoints a side: no graph call, no matches (COLMAP skips such pairs too)
    assert len(runner.match(kpts0[:1], kpts1, desc0[:1], desc1, (640, 480), (640, 480)).matches) == 0


def _bundle_descriptors(rng, m=40, n=30, pruned=()):
    """Column 0 confidence, 1 matchability, 2-3 an identity code; image 1 holds the codes of
    the first n points of image 0 in a random order."""
    codes = rng.random((m, 2)).astype(np.float32) * 100
    desc0 = np.zeros((m, 4), np.float32)
    desc0[:, 0], desc0[:, 1], desc0[:, 2:] = 0.85, 0.5, codes
    keep = [i for i in range(m) if i not in set(pruned)]
    perm = rng.permutation(keep)[:n]
    desc1 = desc0[perm].copy()
    for i in pruned:  # confident (0.95 > thr_0 = 0.9) and unmatchable (0.001 < 0.01): pruned at layer 0
        desc0[i, 0], desc0[i, 1] = 0.95, 0.001
    return desc0, desc1, perm


def test_adaptive_lightglue_stops_at_the_first_confident_layer(graphs):
    rng = np.random.default_rng(1)
    desc0, desc1, perm = _bundle_descriptors(rng)
    kpts0, kpts1 = np.zeros((40, 2), np.float32), np.zeros((30, 2), np.float32)
    result = LightGlueRunner(graphs["bundle"]).match(kpts0, kpts1, desc0, desc1, (640, 480), (640, 480), min_score=0.0)
    # confidence 0.85 is below thr_0 = 0.9 and thr_1 = 0.864, above thr_2 = 0.841: three layers,
    # then layer 2's assignment, whose scores the fixture scales by 0.3
    assert result.stop_layer == 3
    pairs = {tuple(m) for m in result.matches.tolist()}
    assert {(int(i), j) for j, i in enumerate(perm)} <= pairs
    true_scores = [
        s
        for (i, j), s in zip(result.matches.tolist(), result.scores)
        if (i, j) in {(int(a), b) for b, a in enumerate(perm)}
    ]
    assert np.allclose(true_scores, 0.3)
    full = LightGlueRunner(graphs["bundle"], adaptive=False).match(
        kpts0, kpts1, desc0, desc1, (640, 480), (640, 480), min_score=0.0
    )
    assert full.stop_layer == 9 and np.isclose(full.scores.max(), 0.9)  # layer 8 assignment


def test_adaptive_lightglue_prunes_points_and_maps_matches_back_to_the_original_indices(graphs):
    rng = np.random.default_rng(2)
    pruned = list(range(0, 40, 4))  # every fourth point of image 0, interleaved with the rest
    desc0, desc1, perm = _bundle_descriptors(rng, pruned=pruned)
    kpts0, kpts1 = np.zeros((40, 2), np.float32), np.zeros((30, 2), np.float32)
    result = LightGlueRunner(graphs["bundle"]).match(kpts0, kpts1, desc0, desc1, (640, 480), (640, 480), min_score=0.25)
    expected = {(int(i), j) for j, i in enumerate(perm)}
    assert {tuple(m) for m in result.matches.tolist()} == expected
    assert not set(result.matches[:, 0].tolist()) & set(pruned)
    assert result.stop_layer == 3


def test_a_zip_without_a_manifest_is_not_a_lightglue_bundle(tmp_path):
    import zipfile

    path = tmp_path / "x.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("encoder.onnx", b"")
    with pytest.raises(InputError, match="manifest"):
        LightGlueRunner(path)


@pytest.fixture()
def tiny_models(graphs, tmp_path, monkeypatch):
    """The tiny graphs imported into an empty model cache (through the signature check)."""
    from d2p_data.model_setup import verify

    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "models"))
    verify.import_file("aliked-n16rot", graphs["aliked"])
    verify.import_file("aliked-lightglue-adaptive", graphs["bundle"])
    fixed = tmp_path / "fixed.onnx"  # matches by keypoint position; checks the 256x192 image size
    fixed.write_bytes(onnx_fixtures.lightglue_graph((256, 192), (256, 192)))
    verify.import_file("aliked-lightglue", fixed)
    return tmp_path / "models"


def _scene_images(folder, names, size=(256, 192)):
    import cv2

    folder.mkdir()
    rng = np.random.default_rng(3)
    for name in names:
        image = (rng.random((size[1], size[0], 3)) * 60).astype(np.uint8)
        image[50, 70] = 255  # the tiny ALIKED's peak, at (70.5, 50.5) in every image
        cv2.imwrite(str(folder / name), image)


def test_backend_writes_keypoints_descriptors_and_matches_into_the_database(tiny_models, tmp_path, monkeypatch):
    import pycolmap

    from d2p_data.backends import features
    from d2p_data.io import colmap

    written = {}
    real_write = colmap.write_matches_and_verify

    def spy(database, matches, names, pairs_path):
        written.update({(names[a], names[b]): m.tolist() for (a, b), m in matches.items()})
        real_write(database, matches, names, pairs_path)

    monkeypatch.setattr(colmap, "write_matches_and_verify", spy)
    names = ["a.png", "b.png", "c.png"]
    _scene_images(tmp_path / "frames", names)
    (tmp_path / "colmap").mkdir()
    job = features.FeatureJob(
        database=tmp_path / "colmap" / "database.db",
        image_dir=tmp_path / "frames",
        names=names,
        camera=colmap.CameraSettings("RADIAL", True),
        num_threads=1,
        pairs_to_verify_path=tmp_path / "colmap" / "matched.txt",
        features_h5=tmp_path / "colmap" / "features.h5",
        matches_h5=tmp_path / "colmap" / "matches.h5",
        settings=al.AlikedLightGlueOptions(matcher_min_score=0.0, adaptive=False),
    )
    backend = features.get("aliked_lightglue")
    backend.check(job)
    stats = backend.extract(job)
    stats.update(backend.match(job, None))
    assert stats["matcher"] == "aliked-lightglue" and stats["pairs_matched"] == 3
    # the peak matches the peak and the corner the corner, in every pair
    assert written == {pair: [[0, 0], [1, 1]] for pair in (("a.png", "b.png"), ("a.png", "c.png"), ("b.png", "c.png"))}
    with contextlib.closing(pycolmap.Database.open(job.database)) as db:
        assert db.num_cameras() == 1
        images = {img.name: img.image_id for img in db.read_all_images()}
        assert sorted(images) == names
        for image_id in images.values():
            keypoints = np.asarray(db.read_keypoints(image_id))[:, :2]
            assert np.allclose(keypoints, [[70.5, 50.5], [255.5, 191.5]], atol=1e-4)
            descriptors = db.read_descriptors(image_id)
            assert descriptors.type == pycolmap.FeatureExtractorType.ALIKED_N16ROT
            assert np.asarray(descriptors.to_float().data)[0, :2].tolist() == [70.0, 50.0]
        # COLMAP verified every matched pair (two matches are too few: degenerate, and COLMAP
        # then clears the raw matches; tests/real/test_features_real.py checks them on real images)
        for a, b in written:
            assert db.exists_two_view_geometry(images[a], images[b])
    assert job.pairs_to_verify_path.read_text().splitlines() == ["a.png b.png", "a.png c.png", "b.png c.png"]
    # the scores COLMAP's database has no place for
    import h5py

    with h5py.File(job.features_h5) as fh:
        assert np.allclose(fh["a.png/scores"][()], [0.9, 0.9]) and fh["a.png/keypoints"].shape == (2, 2)
    with h5py.File(job.matches_h5) as fh:
        assert fh["a.png/b.png/matches"][()].tolist() == [[0, 0], [1, 1]]
        assert np.allclose(fh["a.png/b.png/scores"][()], 1.0) and fh.attrs["matcher"] == "aliked-lightglue"


def test_backend_matches_only_the_listed_pairs(tiny_models, tmp_path):
    from d2p_data.backends import features

    names = ["a.png", "b.png", "c.png"]
    _scene_images(tmp_path / "frames", names)
    (tmp_path / "colmap").mkdir()
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\nb.png c.png\n")
    job = features.FeatureJob(
        database=tmp_path / "colmap" / "database.db",
        image_dir=tmp_path / "frames",
        names=names,
        camera=colmap.CameraSettings("RADIAL", True),
        num_threads=1,
        pairs_to_verify_path=tmp_path / "colmap" / "matched.txt",
        settings=al.AlikedLightGlueOptions(matcher_min_score=0.0),
    )
    backend = features.get("aliked_lightglue")
    backend.extract(job)
    stats = backend.match(job, pairs)
    assert stats["pairs_matched"] == 2 and stats["matcher"] == "aliked-lightglue-adaptive"


def test_a_missing_model_fails_before_any_work_naming_export_and_fetch(tmp_path, monkeypatch):
    from d2p_data.backends import features

    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "empty"))
    job = features.FeatureJob(
        database=tmp_path / "db.db",
        image_dir=tmp_path,
        names=[],
        camera=colmap.CameraSettings("RADIAL", True),
        num_threads=1,
        settings=al.AlikedLightGlueOptions(),
    )
    with pytest.raises(MissingDependencyError) as info:
        features.get("aliked_lightglue").check(job)
    text = str(info.value) + " " + (info.value.hint or "")
    assert "d2p-data models export aliked-n16rot" in text and "d2p-data models fetch aliked-n16rot" in text
    assert not (tmp_path / "db.db").exists()


def test_missing_matcher_names_both_lightglue_models(tmp_path, monkeypatch, graphs):
    from d2p_data.model_setup import verify

    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "models"))
    verify.import_file("aliked-n16rot", graphs["aliked"])
    with pytest.raises(MissingDependencyError) as info:
        al.resolve_matcher(adaptive=True)
    assert "models export aliked-lightglue-adaptive" in info.value.hint
    assert "models fetch aliked-lightglue" in info.value.hint


def test_fixed_matcher_is_used_when_the_adaptive_bundle_is_missing(tmp_path, monkeypatch, graphs, caplog):
    from d2p_data.model_setup import verify

    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "models"))
    verify.import_file("aliked-lightglue", graphs["lightglue"])
    name, path = al.resolve_matcher(adaptive=True)
    assert name == "aliked-lightglue" and path.name == "aliked-lightglue.onnx"
    assert "fixed-depth" in caplog.text


def test_import_checks_the_signature_of_learned_models(graphs, tmp_path, monkeypatch):
    from d2p_data.model_setup import verify
    from d2p_data.weights import cache

    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "models"))
    with pytest.raises(InputError, match="needs inputs"):
        verify.import_file("aliked-n16rot", graphs["lightglue"])
    with pytest.raises(InputError, match="bundle"):
        verify.import_file("aliked-lightglue-adaptive", graphs["lightglue"])
    verify.import_file("aliked-lightglue", graphs["lightglue"])
    assert cache.record("aliked-lightglue")["source"] == "import"


def test_official_colmap_urls_and_sha256_are_the_ones_compiled_into_pycolmap():
    """The official sources: `url;file;sha256` records in pycolmap's _core library (4.2.1)."""
    import re

    import pycolmap

    from d2p_data.weights import catalogue

    core = open(pycolmap._core.__file__, "rb").read()
    compiled = {
        m.group(2).decode(): (m.group(1).decode(), m.group(3).decode())
        for m in re.finditer(rb"(https://[\x21-\x7e]+?/([\w-]+\.onnx));\2;([0-9a-f]{64})", core)
    }
    for name in ("aliked-n16rot", "aliked-n32", "aliked-lightglue"):
        spec = catalogue.MODELS[name]
        (url,) = [s for s in spec.sources if isinstance(s, catalogue.Url)]
        assert compiled[spec.filename] == (url.url, url.sha256)


def test_vegetation_ingest_without_models_exits_3_naming_the_commands(tmp_path, monkeypatch, cli):
    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "empty"))
    _scene_images(tmp_path / "photos", [f"{i}.png" for i in range(5)])
    result = cli(
        "ingest", tmp_path / "photos", "--category", "vegetation", "--out", tmp_path / "runs", "--no-anonymise"
    )
    assert result.exit_code == 3, result.output
    assert "Traceback" not in result.output
    assert "aliked-n16rot" in result.output and "d2p-data models export" in result.output
    assert not (tmp_path / "runs" / "vegetation" / "photos").exists()  # failed before frames ran


def test_models_cli_imports_verifies_and_lists_learned_models(tiny_models, graphs, cli):
    listed = cli("models", "list")
    assert listed.exit_code == 0
    for name in ("aliked-n16rot", "aliked-n32", "aliked-lightglue", "aliked-lightglue-adaptive"):
        assert name in listed.output
    verified = cli("models", "verify", "aliked-n16rot", "aliked-lightglue-adaptive")
    assert verified.exit_code == 0, verified.output
    assert "keypoints" in verified.output and "matched 64 keypoints" in verified.output
    bad = cli("models", "import", "aliked-lightglue", graphs["aliked"])
    assert bad.exit_code == 2 and "needs inputs" in bad.output
