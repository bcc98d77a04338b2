"""Feature backends for the sfm stage: extract into a COLMAP database, then match pairs.

A backend writes keypoints (and descriptors or matches) into the database; geometric
verification and mapping are the same for every backend. Registration is explicit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from ..errors import InputError
from ..io import colmap


@dataclass(frozen=True)
class FeatureJob:
    database: Path
    image_dir: Path
    names: Sequence[str]
    camera_model: str
    single_camera: bool
    max_image_size: int
    max_num_features: int
    num_threads: int


class FeatureBackend(Protocol):
    name: str

    def extract(self, job: FeatureJob) -> None: ...

    def match(self, job: FeatureJob, pairs_path: Path | None) -> None:
        """Match and verify every pair (pairs_path None) or the pairs listed in pairs_path."""


class SiftBackend:
    """COLMAP's SIFT with brute-force descriptor matching (the D2P-Statues protocol)."""

    name = "sift"

    def extract(self, job: FeatureJob) -> None:
        colmap.extract_sift(job.database, job.image_dir, job.names, colmap.SiftSettings(
            camera_model=job.camera_model, single_camera=job.single_camera,
            max_image_size=job.max_image_size, max_num_features=job.max_num_features,
            num_threads=job.num_threads))

    def match(self, job: FeatureJob, pairs_path: Path | None) -> None:
        if pairs_path is None:
            colmap.match_exhaustive(job.database, job.num_threads)
        else:
            colmap.match_pairs_file(job.database, pairs_path, job.num_threads)


_REGISTRY: dict[str, Callable[[], FeatureBackend]] = {"sift": SiftBackend}
# Named by the D2P protocol; implemented by the learned-feature backend work.
_PLANNED = {"aliked_lightglue": "ALIKED + LightGlue through onnxruntime"}


def names() -> list[str]:
    return sorted(_REGISTRY)


def get(name: str) -> FeatureBackend:
    if name in _REGISTRY:
        return _REGISTRY[name]()
    if name in _PLANNED:
        raise InputError(
            f"feature backend {name!r} ({_PLANNED[name]}) is not available in this version",
            hint="choose feature_backend: sift in scene_manifest.yaml or with --feature-backend sift",
        )
    raise InputError(f"unknown feature backend {name!r}", hint="choose from: " + ", ".join(names()))
