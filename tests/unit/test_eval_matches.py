"""The matches d2p-eval computes (issue 40): every co-visible pair gets its raw matches, a
match repeated at one location is kept once."""

from __future__ import annotations

import numpy as np

from d2p_data.backends.sift import unique_rows


def test_a_match_repeated_at_one_location_is_kept_once_in_order():
    m = np.array([[1, 2, 3, 4], [5, 6, 7, 8], [1, 2, 3, 4], [9, 9, 9, 9], [5, 6, 7, 8.0]])
    assert unique_rows(m).tolist() == [[1, 2, 3, 4], [5, 6, 7, 8], [9, 9, 9, 9]]
    assert unique_rows(m[:1]).tolist() == [[1, 2, 3, 4]] and unique_rows(m[:0]).shape == (0, 4)


def test_every_co_visible_pair_of_the_demo_gets_matches_and_none_twice(orbit_scene, tmp_path):
    """5 of the demo's 129 pairs got no match although the model has 25-28 co-visible points for
    them: COLMAP's matcher drops a pair under 15 matches even when it verifies nothing."""
    from d2p_eval.dataset import load_scene
    from d2p_eval.matches import compute_matches

    scene = load_scene(orbit_scene.root)
    matches = compute_matches(scene, "sift", tmp_path)
    assert set(matches) == set(scene.pairs)
    assert min(len(m) for m in matches.values()) > 0, sorted(len(m) for m in matches.values())[:5]
    assert all(len(np.unique(m, axis=0)) == len(m) for m in matches.values())


def test_raw_matches_under_colmaps_floor_of_15_are_kept(tmp_path):
    """Two images sharing 8 SIFT-like descriptors: COLMAP's matcher cleared such a pair even with
    verification skipped; the evaluator's raw matches keep all 8."""
    import cv2

    from d2p_data.io import colmap

    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(images / name), np.zeros((64, 64, 3), np.uint8))
    database = tmp_path / "database.db"
    ids = colmap.import_images(database, images, ["a.png", "b.png"], colmap.CameraSettings("PINHOLE", True))
    rng = np.random.default_rng(0)

    def unit(n):
        d = rng.random((n, 128)).astype(np.float32)
        return np.minimum(512 * d / np.linalg.norm(d, axis=1, keepdims=True), 255)  # COLMAP's SIFT scale

    shared = unit(8)
    features = {
        ids[name][0]: (rng.uniform(1, 63, (48, 2)), np.vstack([shared, unit(40)])) for name in ("a.png", "b.png")
    }
    colmap.write_features(database, features, "sift")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\n")
    colmap.match_pairs_file(database, pairs, 1, verify=False)
    assert len(colmap.raw_matches(database, [("a.png", "b.png")])[("a.png", "b.png")]) == 8
