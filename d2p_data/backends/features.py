"""Feature backends for the sfm stage: extract into a COLMAP database, then match pairs.

A backend writes keypoints (and descriptors or matches) into the database; geometric
verification and mapping are the same for every backend. Registration is explicit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol, get_args

from ..errors import InputError
from ..io import colmap
from ..io.pair_lists import read_pairs
from ..log import progress_bar
from .aliked_lightglue import AlikedLightGlueBackend, AlikedLightGlueOptions


@dataclass(frozen=True)
class FeatureJob:
    database: Path
    image_dir: Path
    names: Sequence[str]
    camera: colmap.CameraSettings
    max_image_size: int
    max_num_features: int
    num_threads: int
    matched_pairs_path: Path | None = None  # where a learned backend lists its matched pairs for verification
    features_h5: Path | None = None  # where a learned backend keeps keypoint scores
    matches_h5: Path | None = None  # ... and match scores
    learned: AlikedLightGlueOptions = AlikedLightGlueOptions()  # the learned-feature backend's settings


class FeatureBackend(Protocol):
    name: str

    def check(self, job: FeatureJob) -> None:
        """Fail fast (a missing model) before any extraction."""

    def check_models(self, settings: AlikedLightGlueOptions) -> None:
        """Every model file these settings load is present (MissingDependencyError otherwise)."""

    def fingerprint(self, settings: AlikedLightGlueOptions) -> dict:
        """sha256 of the model files the backend would load ({} when it loads none)."""

    def extract(self, job: FeatureJob) -> dict:
        """Write keypoints (and descriptors) into the database; returns figures for the summary."""

    def match(self, job: FeatureJob, pairs_path: Path | None) -> dict:
        """Match and verify every pair (pairs_path None) or the pairs listed in pairs_path."""


class SiftBackend:
    """COLMAP's SIFT with brute-force descriptor matching (the D2P-Statues protocol)."""

    name = "sift"

    def check(self, job: FeatureJob) -> None:
        return None

    def check_models(self, settings: AlikedLightGlueOptions) -> None:
        return None

    def fingerprint(self, settings: AlikedLightGlueOptions) -> dict:
        return {}

    def extract(self, job: FeatureJob) -> dict:
        with progress_bar(desc="sfm: sift features", total=len(job.names), unit="image") as bar:
            colmap.extract_sift(
                job.database,
                job.image_dir,
                job.names,
                colmap.SiftSettings(
                    camera=job.camera,
                    max_image_size=job.max_image_size,
                    max_num_features=job.max_num_features,
                    num_threads=job.num_threads,
                ),
                on_progress=bar.update,
            )
        return {}

    def match(self, job: FeatureJob, pairs_path: Path | None) -> dict:
        n = len(job.names)
        total = n * (n - 1) // 2 if pairs_path is None else len(read_pairs(pairs_path))
        with progress_bar(desc="sfm: matching", total=total, unit="pair") as bar:
            if pairs_path is None:
                colmap.match_exhaustive(job.database, job.num_threads, on_progress=bar.update)
            else:
                colmap.match_pairs_file(job.database, pairs_path, job.num_threads, on_progress=bar.update)
        return {}


# The backend names as a type: the sfm option is checked against it when options are read
# (a manifest typo fails at load, the CLI lists the choices), before any stage runs.
BackendName = Literal["sift", "aliked_lightglue"]
_REGISTRY: dict[str, Callable[[], FeatureBackend]] = {"sift": SiftBackend, "aliked_lightglue": AlikedLightGlueBackend}
assert set(_REGISTRY) == set(get_args(BackendName)), "every backend name has a backend"


def names() -> list[str]:
    return sorted(_REGISTRY)


def get(name: str) -> FeatureBackend:
    if name in _REGISTRY:
        return _REGISTRY[name]()
    raise InputError(f"unknown feature backend {name!r}", hint="choose from: " + ", ".join(names()))
