"""The adapter's pair matching with and without COLMAP's geometric verification (d2p-eval reads
the raw matches and skips it)."""

from __future__ import annotations

import contextlib
import itertools

import numpy as np

from d2p_data import synthetic
from d2p_data.io import colmap
from d2p_data.io.pair_lists import write_pairs


def _orbit_images(folder, count=4) -> list[str]:
    import cv2

    spec = synthetic.OrbitSpec(width=480, height=360, focal=420.0)
    noise, rays = synthetic._Noise(0), synthetic._undistorted_rays(spec)
    folder.mkdir()
    names = []
    for k in range(count):
        R, t = synthetic.orbit_pose(spec, 1.5 * k)
        names.append(f"f{k}.png")
        cv2.imwrite(str(folder / names[-1]), synthetic.render(spec, R, t, noise, rays))
    return names


def _verified_pairs(database) -> int:
    import pycolmap

    with contextlib.closing(pycolmap.Database.open(database)) as db:
        _, geometries = db.read_two_view_geometries()
    return sum(len(g.inlier_matches) > 0 for g in geometries)


def test_raw_matches_are_the_same_with_and_without_verification(tmp_path):
    images = tmp_path / "images"
    names = _orbit_images(images)
    pairs = list(itertools.combinations(names, 2))
    found, verified = {}, {}
    for verify in (True, False):
        work = tmp_path / str(verify)
        work.mkdir()
        write_pairs(work / "pairs.txt", pairs)
        settings = colmap.SiftSettings(
            camera=colmap.CameraSettings("PINHOLE", single_camera=False),
            max_image_size=640,
            max_num_features=2048,
            num_threads=1,
        )
        with colmap.colmap_log(work / "colmap.log"):
            colmap.extract_sift(work / "database.db", images, names, settings)
            colmap.match_pairs_file(work / "database.db", work / "pairs.txt", 1, verify=verify)
        found[verify] = colmap.raw_matches(work / "database.db", pairs)
        verified[verify] = _verified_pairs(work / "database.db")
    assert verified[True] > 0 and verified[False] == 0  # verification ran only where asked for
    assert sum(len(m) for m in found[True].values()) > 100
    assert found[True].keys() == found[False].keys()
    for pair in pairs:
        np.testing.assert_array_equal(found[True][pair], found[False][pair])
