"""Feature backends: the one registry the sfm stage, crosscheck, the error bars and the
evaluator's matchers read. A backend is one module (sift.py, aliked_lightglue.py) and one line
in REGISTRY; `register` adds one at run time (a plugin, the tests' toy backend).

What a backend does for each reader:

* the sfm stage: `extract` keypoints (and descriptors) into a COLMAP database, `match` pairs
  there; geometric verification and mapping are the same for every backend. `check` and
  `check_models` fail fast on a missing model, `fingerprint` hashes the models it loads;
* the evaluator (d2p_eval/matches.py): `pair_matches`, every pair's raw matches (no geometric
  verification: the estimators' RANSAC sees every match), and `match_key`, what decides them
  (settings, model sha256, the device), which the evaluator's cache key carries;
* crosscheck: `crosscheck_partner`, the backend a second reconstruction uses by default;
* the error bars (d2p_data/error_bars.py): `systematic_deg`, the shared keypoint displacement
  calibrated on real photos, and `recorded_keypoint_side`, the side of the image keypoints were
  found on, from the sfm options a scene recorded;
* the database's size check and sfm.json: `max_keypoints`, `descriptor_bytes`, `device`.

A backend's settings are its own typed object (`settings(sfm_options)` takes it out of the sfm
stage's options); the evaluator uses `settings(None)`, the defaults.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..errors import InputError
from ..io import colmap
from .aliked_lightglue import AlikedLightGlueBackend
from .sift import SiftBackend


@dataclass(frozen=True)
class FeatureJob:
    database: Path
    image_dir: Path
    names: Sequence[str]
    camera: colmap.CameraSettings
    num_threads: int
    settings: Any  # the backend's own settings (FeatureBackend.settings)
    pairs_to_verify_path: Path | None = None  # where a backend that matches itself lists the pairs to verify
    features_h5: Path | None = None  # where a learned backend keeps keypoint scores
    matches_h5: Path | None = None  # ... and match scores


Matches = dict[tuple[str, str], np.ndarray]  # pair -> [N, 4] rows x1, y1, x2, y2 (COLMAP coordinates)


class FeatureBackend(Protocol):
    name: str
    descriptor_bytes: int  # one descriptor in the database (SIFT 128, ALIKED 512)
    systematic_deg: float  # the error bars' shared keypoint displacement, an angle
    crosscheck_partner: str  # the backend a crosscheck reconstructs with by default

    def settings(self, sfm_options: Any | None) -> Any:
        """This backend's settings out of the sfm stage's options (None: its defaults)."""

    def recorded_keypoint_side(self, sfm_options: dict) -> int | None:
        """The longest side of the image keypoints were found on, from a scene's recorded sfm options."""

    def max_keypoints(self, settings: Any) -> int: ...

    def device(self, settings: Any) -> str:
        """What runs (cpu, cuda), not what was asked."""

    def check(self, job: FeatureJob) -> None:
        """Fail fast (a missing model) before any extraction."""

    def check_models(self, settings: Any) -> None:
        """Every model file these settings load is present (MissingDependencyError otherwise)."""

    def fingerprint(self, settings: Any) -> dict:
        """sha256 of the model files the backend would load ({} when it loads none)."""

    def extract(self, job: FeatureJob) -> dict:
        """Write keypoints (and descriptors) into the database; returns figures for the summary."""

    def match(self, job: FeatureJob, pairs_path: Path | None) -> dict:
        """Match and verify every pair (pairs_path None) or the pairs listed in pairs_path."""

    def match_key(self, settings: Any) -> dict:
        """What decides pair_matches' result besides the images: settings, model sha256, device, version."""

    def pair_matches(
        self,
        image_dir: Path,
        pairs: list[tuple[str, str]],
        settings: Any,
        *,
        work_dir: Path,
        label: str,
        num_threads: int,
    ) -> Matches:
        """Every pair's matches, unverified; work_dir: a folder for temporary files."""


REGISTRY: dict[str, Callable[[], FeatureBackend]] = {
    "sift": SiftBackend,
    "aliked_lightglue": AlikedLightGlueBackend,
}


def register(name: str, factory: Callable[[], FeatureBackend]) -> None:
    """Add a backend under `name` (its factory's instances carry that name)."""
    if name in REGISTRY:
        raise ValueError(f"a feature backend {name!r} is registered already")
    REGISTRY[name] = factory


def unregister(name: str) -> None:
    REGISTRY.pop(name, None)


def names() -> list[str]:
    return sorted(REGISTRY)


def check_name(name: str) -> str:
    """ValueError naming the choices, for an options check."""
    if name not in REGISTRY:
        raise ValueError(f"feature_backend: expected one of {', '.join(map(repr, names()))}, got {name!r}")
    return name


def get(name: str) -> FeatureBackend:
    if name in REGISTRY:
        return REGISTRY[name]()
    raise InputError(f"unknown feature backend {name!r}", hint="choose from: " + ", ".join(names()))
