"""Correspondences per pair: read from the reference HDF5 layout, or computed and cached.

Reference layout (formats.md): one HDF5 file per scene, dataset `"<key1>-<key2>"` with rows
`[x1, y1, x2, y2]` (optionally a 5th score column), keys like `images\\frame_00012.jpg`.
Computed matches are written in that same layout to `<out>/matches/<category>/<scene>_<matcher>.h5`,
so a rerun reuses them and the reference can read them (`d2p-eval export --matches` copies them):
* `sift`: COLMAP SIFT and its nearest-neighbour matcher with ratio and cross check;
* `aliked_lightglue`: the sfm stage's ALIKED keypoints and LightGlue matcher through
  onnxruntime (d2p_data.backends.aliked_lightglue), the same models and settings.
Neither applies geometric verification: the estimators' RANSAC sees every match. A cached file
is reused only when its metadata (the matcher's settings and model sha256, the scene's category
and name, and the sha256 of its pair list and images) equal the run's.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from d2p_data.backends import aliked_lightglue as al
from d2p_data.backends.aliked_lightglue import AlikedLightGlueBackend, AlikedLightGlueOptions
from d2p_data.backends.lightglue_runner import LightGlueRunner
from d2p_data.backends.onnx_session import device_in_use
from d2p_data.errors import InputError
from d2p_data.io import colmap, pair_lists, reference_layout
from d2p_data.io.fsutil import is_regular_file, require_regular_file
from d2p_data.io.hashing import sha256_file
from d2p_data.log import progress_bar
from d2p_data.weights import cache

from .dataset import EvalScene

log = logging.getLogger(__name__)
MATCHERS = ("sift", "aliked_lightglue")


def holds_matches(path: Path) -> bool:
    """Whether an HDF5 file is a matches file, by its content: datasets named '<key1>-<key2>'
    of shape (N, 4) or (N, 5). A scene file (<scene>.h5: '<key>_R', '_K', ...) or a depth file
    ('<key>_depth') has none, whatever its file name."""
    import h5py

    if not is_regular_file(path):
        return False
    try:
        with h5py.File(path, "r") as fh:
            for name in fh:
                item = fh[name]
                if (
                    isinstance(item, h5py.Dataset)
                    and item.ndim == 2
                    and item.shape[1] in (4, 5)
                    and "-" in name
                    and not reference_layout.is_per_image_dataset(name)
                ):
                    return True
    except OSError:
        return False
    return False


def find_matches_file(matches: Path, scene: str) -> Path:
    """A file as given; in a folder, the scene's matches file among `<scene>*.h5`, in the
    folder itself or in the scene's own work folder `<scene>/` (the reference layout)."""
    matches = Path(matches)
    if matches.exists() and not matches.is_dir():
        return require_regular_file(matches, "matches file")
    candidates = []
    for folder in (matches, matches / scene):
        candidates += sorted(folder.glob(f"{scene}.h5")) + sorted(folder.glob(f"{scene}_*.h5"))
    for candidate in candidates:  # never opened: open() on a FIFO blocks until it is killed
        require_regular_file(candidate, "matches file")
    found = [c for c in candidates if holds_matches(c)]
    if not found:
        raise InputError(
            f"holds no matches file for scene {scene}",
            path=matches,
            hint=f"expected {scene}_<matcher>.h5 (datasets '<key1>-<key2>', N x 4) in it or in {scene}/",
        )
    return found[0]


def _reuse(cached: Path, pairs: list[tuple[str, str]], meta: dict) -> dict[tuple[str, str], np.ndarray] | None:
    """A cached matches file's matches when it covers the pairs and was made with `meta`."""
    if not cached.is_file():
        return None
    import h5py

    with h5py.File(cached, "r") as fh:
        stored = dict(fh["metadata"].attrs) if "metadata" in fh else {}
    if {k: str(v) for k, v in stored.items()} != {k: str(v) for k, v in meta.items()}:
        log.info("%s: made with other settings or models; recomputing", cached)
        return None
    try:
        return reference_layout.read_matches_h5(cached, pairs)
    except InputError:
        log.info("%s: cached matches do not cover the pairs; recomputing", cached)
        return None


def compute_matches(scene: EvalScene, matcher: str, cache_dir: Path) -> dict[tuple[str, str], np.ndarray]:
    """Matches of every pair of the scene with a named matcher (MATCHERS), cached."""
    check_matcher(matcher, models=False)
    compute = sift_matches if matcher == "sift" else aliked_lightglue_matches
    return compute(scene, cache_dir)


def cached_matches_path(scene: EvalScene, matcher: str, cache_dir: Path) -> Path:
    """Where compute_matches keeps a scene's matches: a folder per category, so two scenes of
    one name in two categories never share a file, and the name the reference's matchers give
    it (`<scene>_<matcher>.h5`)."""
    return Path(cache_dir) / scene.category / f"{scene.name}_{matcher}.h5"


def scene_content(scene: EvalScene) -> str:
    """sha256 of what a pair's matches are computed from: the names and bytes of the scene's
    images (a pair's matches depend on its two images only; whether a cached file covers the
    pairs asked for is checked when it is read). A file made for other images (a rebuilt
    scene, another scene of the same name) is never reused."""
    import hashlib

    digest = hashlib.sha256()
    for name in sorted(scene.images):
        digest.update(f"{name} {sha256_file(scene.image_dir / name)}\n".encode())
    return digest.hexdigest()


def check_matcher(matcher: str, *, models: bool = True) -> None:
    """Fail before any work when a matcher is unknown or (models) its model files are missing."""
    if matcher not in MATCHERS:
        raise InputError(f"unknown matcher {matcher!r}", hint=f"one of {', '.join(MATCHERS)}, or --matches FILE")
    if models and matcher == "aliked_lightglue":
        AlikedLightGlueBackend().check_models(AlikedLightGlueOptions())


# 2: pairs under COLMAP's 15-match floor keep their matches; a match repeated at one location
# (SIFT's several orientations of one keypoint) is kept once
SIFT_MATCHES_VERSION = 2


def unique_rows(matches: np.ndarray) -> np.ndarray:
    """Each [x1, y1, x2, y2] once, in the order first met: SIFT gives a keypoint one descriptor
    per dominant orientation, and two such keypoints at one location matched to the same point
    would weigh that correspondence twice in RANSAC and in the inlier count (6.6 % of the rows
    on the demo)."""
    if len(matches) < 2:
        return matches
    _, first = np.unique(matches, axis=0, return_index=True)
    return matches[np.sort(first)]


def sift_matches(
    scene: EvalScene, cache_dir: Path, *, max_num_features: int = 8192, max_image_size: int = 1600, num_threads: int = 2
) -> dict[tuple[str, str], np.ndarray]:
    """SIFT matches of every pair, computed once with COLMAP and cached in the reference layout."""
    cached = cached_matches_path(scene, "sift", cache_dir)
    cached.parent.mkdir(parents=True, exist_ok=True)

    # the device is part of the key: GPU SIFT's features are not the CPU's
    meta = {
        "matcher": "sift",
        "version": SIFT_MATCHES_VERSION,
        "max_num_features": max_num_features,
        "max_image_size": max_image_size,
        "device": colmap.sift_device(),
        "scene": f"{scene.category}/{scene.name}",
        "content_sha256": scene_content(scene),
    }
    reused = _reuse(cached, scene.pairs, meta)
    if reused is not None:
        return reused

    names = sorted({n for pair in scene.pairs for n in pair})
    with tempfile.TemporaryDirectory(dir=cached.parent, prefix=".sift-") as tmp:
        db = Path(tmp) / "database.db"
        pairs_txt = Path(tmp) / "pairs.txt"
        pair_lists.write_pairs(pairs_txt, scene.pairs)
        settings = colmap.SiftSettings(
            camera=colmap.CameraSettings("PINHOLE", single_camera=False),
            max_image_size=max_image_size,
            max_num_features=max_num_features,
            num_threads=num_threads,
        )
        with colmap.colmap_log(Path(tmp) / "colmap.log"):
            with progress_bar(desc=f"{scene.name}: sift features", total=len(names), unit="image") as bar:
                colmap.extract_sift(db, scene.image_dir, names, settings, on_progress=bar.update)
            with progress_bar(desc=f"{scene.name}: matching", total=len(scene.pairs), unit="pair") as bar:
                colmap.match_pairs_file(db, pairs_txt, num_threads, on_progress=bar.update, verify=False)
        matches = {pair: unique_rows(m) for pair, m in colmap.raw_matches(db, scene.pairs).items()}
    reference_layout.write_matches_h5(cached, matches, meta)
    return reference_layout.read_matches_h5(cached, scene.pairs, scene.image_sizes())  # as a rerun reads them


def aliked_lightglue_matches(
    scene: EvalScene, cache_dir: Path, settings=None, threads: int = -1
) -> dict[tuple[str, str], np.ndarray]:
    """ALIKED + LightGlue matches of every pair with the sfm backend's models and settings
    (AlikedLightGlueOptions()), cached in the reference layout; keypoints in COLMAP coordinates as
    SIFT's (the first pixel spans [0, 1))."""

    s = settings or al.AlikedLightGlueOptions()
    extractor_path = cache.resolve(s.extractor)
    matcher_name, matcher_path = al.resolve_matcher(s.adaptive)
    meta = {
        "matcher": "aliked_lightglue",
        "extractor": s.extractor,
        "extractor_sha256": sha256_file(extractor_path),
        "lightglue": matcher_name,
        "lightglue_sha256": sha256_file(matcher_path),
        "max_image_size": s.max_image_size,
        "max_keypoints": s.max_keypoints,
        "min_score": s.min_score,
        "matcher_min_score": s.matcher_min_score,
        "device": device_in_use(s.providers),
        "scene": f"{scene.category}/{scene.name}",
        "content_sha256": scene_content(scene),
    }
    cached = cached_matches_path(scene, "aliked_lightglue", cache_dir)
    cached.parent.mkdir(parents=True, exist_ok=True)
    reused = _reuse(cached, scene.pairs, meta)
    if reused is not None:
        return reused
    extractor = al.AlikedExtractor(extractor_path, threads=threads, providers=s.providers)
    features: dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]] = {}
    names = sorted({n for pair in scene.pairs for n in pair})
    with progress_bar(desc=f"{scene.name}: ALIKED", total=len(names), unit="image") as bar:
        for name in names:
            rgb = al.read_rgb(scene.image_dir / name)
            points, descriptors, _ = extractor.extract(
                rgb, max_side=s.max_image_size, max_keypoints=s.max_keypoints, min_score=s.min_score
            )
            features[name] = (points.astype(np.float64), descriptors, (rgb.shape[1], rgb.shape[0]))
            bar.update(1)
    runner = LightGlueRunner(matcher_path, adaptive=s.adaptive, threads=threads, providers=s.providers)
    matches = {}
    with progress_bar(desc=f"{scene.name}: LightGlue", total=len(scene.pairs), unit="pair") as bar:
        for a, b in scene.pairs:
            (k0, d0, size0), (k1, d1, size1) = features[a], features[b]
            # LightGlue takes pixel centres at integers; the matches keep COLMAP's coordinates
            result = runner.match(k0 - 0.5, k1 - 0.5, d0, d1, size0, size1, min_score=s.matcher_min_score)
            index = result.matches
            matches[(a, b)] = np.hstack([k0[index[:, 0]], k1[index[:, 1]]]) if len(index) else np.zeros((0, 4))
            bar.update(1)
    reference_layout.write_matches_h5(cached, matches, meta)
    return reference_layout.read_matches_h5(cached, scene.pairs, scene.image_sizes())  # as a rerun reads them
