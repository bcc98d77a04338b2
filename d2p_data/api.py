"""The Python API in a few calls (docs/api.md); `d2p_data` re-exports these names.

    import d2p_data
    result = d2p_data.ingest_source("statue.mp4", out="runs", category="statues")
    scene = d2p_data.open_scene("runs/statues/statue")
    reports = d2p_data.validate_path(scene.root)

Each call is the one the command line makes: same options, same files, same errors
(d2p_data.errors.D2PError with a path and a hint).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .build import build_dataset as build
from .crosscheck import run_crosscheck
from .errors import InputError
from .ingest import IngestResult, ingest, options_from_meta, scene_spec
from .manifest import load_manifest
from .runner import run_stages as run_selected
from .scene import SceneDir
from .validate import validate_path as validate


def ingest_source(
    source: str | Path,
    out: str | Path = "runs",
    *,
    category: str = "statues",
    name: str | None = None,
    manifest: str | Path | None = None,
    options: dict[str, dict[str, Any]] | None = None,
    anonymise: bool | None = None,
    force: bool = False,
    until: str | None = None,
) -> IngestResult:
    """A video (or a folder of images) through every stage into `out/<category>/<name>`, as
    `d2p-data ingest` does. `options`: stage -> option -> value, e.g. {"frames": {"fps": 2}}
    (the command line's --set); `manifest`: take presets and this scene's entry from it."""
    spec, categories = scene_spec(
        Path(source), name=name, category=category, manifest=Path(manifest) if manifest else None, anonymise=anonymise
    )
    return ingest(spec, Path(out), manifest_categories=categories, overrides=options or {}, force=force, until=until)


def open_scene(path: str | Path) -> SceneDir:
    """A scene folder built by d2p-data (one with scene.json): every path of it, its metadata."""
    scene = SceneDir(Path(path))
    if not scene.scene_json_path.is_file():
        raise InputError(
            "not a scene folder (no scene.json)", path=path, hint="give OUT/CATEGORY/SCENE of an ingest or a build"
        )
    return scene


def run_stages(
    scene: SceneDir,
    stages: list[str] | None = None,
    *,
    options: dict[str, dict[str, Any]] | None = None,
    force: bool = False,
):
    """Run some stages of a scene again with its recorded options (and `options` on top), as
    `d2p-data STAGE SCENE` does; stages: names in pipeline order (default: all)."""
    return run_selected(scene, options_from_meta(scene, options or {}), select=stages, force=force)


def validate_path(path: str | Path, *, deep: bool = False):
    """Every rule of `d2p-data validate` on a scene folder, a tarball or a dataset root: one
    validate.SceneReport per scene and package (`.passed`, `.checks`); deep: also recompute
    every pair's error bar from the model (`--deep`)."""

    return validate(Path(path), deep=deep)


def crosscheck_scene(path: str | Path):
    """A published scene reconstructed again with the other feature backend and compared, as
    `d2p-data crosscheck` does: a crosscheck.CrosscheckResult (`.record`, `.flagged`)."""

    return run_crosscheck(open_scene(path))


def build_dataset(manifest: str | Path, out: str | Path = "runs", *, jobs: int = 1, **kwargs):
    """Every scene of a manifest, as `d2p-data build` does; build.SceneOutcome per scene."""

    return build(load_manifest(Path(manifest)), Path(out), jobs=jobs, **kwargs)
