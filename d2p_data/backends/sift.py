"""COLMAP's SIFT with brute-force descriptor matching (the D2P-Statues protocol), for the sfm
stage (into its database) and for the evaluator (every pair's raw matches)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..io import colmap, pair_lists
from ..io.pair_lists import read_pairs
from ..log import progress_bar


@dataclass(frozen=True)
class SiftSettings:
    """The SIFT backend's settings: the sfm options' max_image_size and max_num_features; the
    evaluator's sift matcher uses these defaults, the sfm stage's own."""

    max_image_size: int = 1600
    max_num_features: int = 8192


DEFAULTS = SiftSettings()
# 2: pairs under COLMAP's 15-match floor keep their matches; a match repeated at one location
# (SIFT's several orientations of one keypoint) is kept once
PAIR_MATCHES_VERSION = 2


def unique_rows(matches: np.ndarray) -> np.ndarray:
    """Each [x1, y1, x2, y2] once, in the order first met: SIFT gives a keypoint one descriptor
    per dominant orientation, and two such keypoints at one location matched to the same point
    would weigh that correspondence twice in RANSAC and in the inlier count (6.6 % of the rows
    on the demo)."""
    if len(matches) < 2:
        return matches
    _, first = np.unique(matches, axis=0, return_index=True)
    return matches[np.sort(first)]


class SiftBackend:
    name = "sift"
    descriptor_bytes = 128
    # fitted on Herz-Jesu-P8 (1.0 px at its 1379 px focal length), checked on fountain-P11 and
    # the rendered scenes (d2p_data/error_bars.py, docs/stages.md)
    systematic_deg = 0.04
    crosscheck_partner = "aliked_lightglue"

    def settings(self, sfm_options: Any | None) -> SiftSettings:
        if sfm_options is None:
            return DEFAULTS
        return SiftSettings(sfm_options.max_image_size, sfm_options.max_num_features)

    def recorded_keypoint_side(self, sfm_options: dict) -> int | None:
        return sfm_options.get("max_image_size")

    def max_keypoints(self, settings: SiftSettings) -> int:
        return settings.max_num_features

    def device(self, settings: SiftSettings) -> str:
        return colmap.sift_device()

    def check(self, job) -> None:
        return None

    def check_models(self, settings: SiftSettings) -> None:
        return None

    def fingerprint(self, settings: SiftSettings) -> dict:
        return {}

    def extract(self, job) -> dict:
        s: SiftSettings = job.settings
        with progress_bar(desc="sfm: sift features", total=len(job.names), unit="image") as bar:
            colmap.extract_sift(
                job.database,
                job.image_dir,
                job.names,
                colmap.SiftSettings(
                    camera=job.camera,
                    max_image_size=s.max_image_size,
                    max_num_features=s.max_num_features,
                    num_threads=job.num_threads,
                ),
                on_progress=bar.update,
            )
        return {}

    def match(self, job, pairs_path: Path | None) -> dict:
        n = len(job.names)
        total = n * (n - 1) // 2 if pairs_path is None else len(read_pairs(pairs_path))
        with progress_bar(desc="sfm: matching", total=total, unit="pair") as bar:
            if pairs_path is None:
                colmap.match_exhaustive(job.database, job.num_threads, on_progress=bar.update)
            else:
                colmap.match_pairs_file(job.database, pairs_path, job.num_threads, on_progress=bar.update)
        return {}

    def match_key(self, settings: SiftSettings) -> dict:
        # the device is part of the key: GPU SIFT's features are not the CPU's
        return {
            "version": PAIR_MATCHES_VERSION,
            "max_num_features": settings.max_num_features,
            "max_image_size": settings.max_image_size,
            "device": colmap.sift_device(),
        }

    def pair_matches(
        self,
        image_dir: Path,
        pairs: list[tuple[str, str]],
        settings: SiftSettings,
        *,
        work_dir: Path,
        label: str,
        num_threads: int,
    ) -> dict[tuple[str, str], np.ndarray]:
        """COLMAP's SIFT and its nearest-neighbour matcher with ratio and cross check, one
        PINHOLE camera per image, in a database of its own under work_dir."""
        names = sorted({n for pair in pairs for n in pair})
        db, pairs_txt = work_dir / "database.db", work_dir / "pairs.txt"
        pair_lists.write_pairs(pairs_txt, pairs)
        extraction = colmap.SiftSettings(
            camera=colmap.CameraSettings("PINHOLE", single_camera=False),
            max_image_size=settings.max_image_size,
            max_num_features=settings.max_num_features,
            num_threads=num_threads,
        )
        with colmap.colmap_log(work_dir / "colmap.log"):
            with progress_bar(desc=f"{label}: sift features", total=len(names), unit="image") as bar:
                colmap.extract_sift(db, image_dir, names, extraction, on_progress=bar.update)
            with progress_bar(desc=f"{label}: matching", total=len(pairs), unit="pair") as bar:
                colmap.match_pairs_file(db, pairs_txt, num_threads, on_progress=bar.update, verify=False)
        return {pair: unique_rows(m) for pair, m in colmap.raw_matches(db, pairs).items()}
