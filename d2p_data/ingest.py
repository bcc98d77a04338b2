"""Ingest: one source (a video or an image folder) into one scene folder, every stage run.

What the scene is (`scene_spec`: the source, a manifest entry, the command line), the scene
folder and its scene.json (`open_or_create_scene`), the options each stage gets
(`resolve_options`), then runner.run_stages and the scene's report. Option precedence: stage
defaults < category preset (code, then manifest) < the scene's manifest options < command-line
values.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import scene_record
from ._version import __version__
from .categories import CATEGORY_DEFAULTS
from .errors import InputError
from .io import colmap
from .io.fsutil import CreatedPaths, ensure_writable_dir, exclusive_lock, is_inside, require_regular_file
from .io.hashing import sha256_file, sha256_tree
from .io.images import check_no_unread_photos, list_images
from .io.video import probe_video
from .log import get_logger
from .manifest import SceneSpec, load_manifest
from .options import merge_layers, options_from_dict, result_options
from .protocol import SCENE_SCHEMA
from .runner import StageOutcome, run_stages
from .scene import SceneDir
from .scene_report import render_scene
from .stages import STAGE_NAMES, STAGES, stage_by_name
from .stages.frames import FramesOptions, check_video_length
from .state import SceneState, now_iso

log = get_logger(__name__)

META_SCHEMA = SCENE_SCHEMA  # d2p_data/protocol.py: the published scene.json's version


def describe_source(source: Path, frames_opts: FramesOptions) -> dict[str, Any]:
    """Check a source before anything is written; returns its provenance record."""
    source = Path(source).expanduser().resolve()
    if not source.exists():
        raise InputError("no such file or folder", path=source, hint="check the path")
    if not source.is_dir():
        require_regular_file(source, "source", hint="give a video file or a folder of images")
    if source.is_dir():
        check_no_unread_photos(source)
        images = list_images(source)
        if not images:
            raise InputError(
                "folder holds no images (jpg, png, tif, bmp, webp, heic)",
                path=source,
                hint="give a video file or a folder of images",
            )
        return {"path": str(source), "kind": "images", "images": len(images), "sha256": sha256_tree(images, source)}

    info = probe_video(source)
    check_video_length(info, frames_opts)
    return {
        "path": str(source),
        "kind": "video",
        "sha256": sha256_file(source),
        "bytes": source.stat().st_size,
        "container": info.container,
        "codec": info.codec,
        "size": [info.width, info.height],
        "rotation": info.rotation,
        "duration_s": info.duration_s,
        "average_fps": info.average_fps,
        "colour": info.colour.record() if info.colour else None,
    }


def resolve_options(
    category: str,
    *,
    manifest_categories: dict | None = None,
    scene_options: dict | None = None,
    overrides: dict | None = None,
) -> dict[str, Any]:
    """stage name -> frozen options for every implemented stage."""
    if category not in CATEGORY_DEFAULTS and category not in (manifest_categories or {}):
        known = sorted(set(CATEGORY_DEFAULTS) | set(manifest_categories or {}))
        raise InputError(f"unknown category {category!r}", hint="known categories: " + ", ".join(known))
    layers = [
        CATEGORY_DEFAULTS.get(category, {}),
        (manifest_categories or {}).get(category, {}),
        scene_options or {},
        overrides or {},
    ]
    resolved = {}
    for stage in STAGES:
        values = merge_layers(stage.options_type, [layer.get(stage.name, {}) for layer in layers])
        resolved[stage.name] = options_from_dict(stage.options_type, values, where=f"options.{stage.name}")
    return resolved


def with_anonymise_flag(options: dict[str, Any], anonymise: bool) -> dict[str, Any]:
    """The scene-level `anonymise:` switch becomes part of the anonymise options, so flipping it
    reruns that stage (and everything after it)."""
    return {**options, "anonymise": dataclasses.replace(options["anonymise"], enabled=bool(anonymise))}


def options_from_meta(scene: SceneDir, overrides: dict | None = None) -> dict[str, Any]:
    """Options a scene was created with (scene.json), with command-line overrides on top."""
    meta = scene.read_meta()
    options = resolve_options(
        meta["category"],
        manifest_categories={meta["category"]: {}},
        scene_options=meta.get("options", {}),
        overrides=overrides,
    )
    return with_anonymise_flag(options, meta.get("anonymise", True))


def new_meta(spec: SceneSpec, source_record: dict, options: dict[str, Any]) -> dict[str, Any]:

    return {
        "schema": META_SCHEMA,
        "name": spec.name,
        "category": spec.category,
        "tool": {"name": "d2p-data", "version": __version__, "pycolmap": colmap.version()},
        "created": now_iso(),
        "source": source_record,
        "device": spec.device,
        "licence": spec.licence,
        "anonymise": spec.anonymise,
        "ground_truth": str(spec.ground_truth) if spec.ground_truth else None,
        # What the result depends on: thread counts are not recorded (nor published).
        "options": {name: result_options(opts) for name, opts in options.items()},
    }


@dataclass
class IngestResult:
    scene: SceneDir
    outcomes: list[StageOutcome] = field(default_factory=list)

    @property
    def rejected(self) -> StageOutcome | None:
        last = self.outcomes[-1] if self.outcomes else None
        if last and (last.status == "rejected" or last.previous == "rejected"):
            return last
        return None


def scene_spec(
    source: Path,
    *,
    name: str | None = None,
    category: str = "statues",
    manifest: Path | None = None,
    ground_truth: Path | None = None,
    anonymise: bool | None = None,
) -> tuple[SceneSpec, dict]:
    """The scene to ingest and the manifest's category presets: the manifest's entry of that
    name when there is one (its options, licence, anonymise switch), else a bare spec; the
    source, the ground truth and the anonymise switch given here win."""
    name = name or Path(source).stem
    categories: dict = {}
    spec = SceneSpec(name=name, category=category, source=Path(source), ground_truth=ground_truth)
    if manifest is not None:
        loaded = load_manifest(manifest)
        categories = loaded.categories
        if any(s.name == name for s in loaded.scenes):
            found = loaded.scene(name)
            spec = dataclasses.replace(found, source=Path(source), ground_truth=ground_truth or found.ground_truth)
    if anonymise is not None:
        spec = dataclasses.replace(spec, anonymise=anonymise)
    if ground_truth is not None and not Path(ground_truth).is_file():
        raise InputError("ground-truth file not found", path=ground_truth)
    return spec, categories


def open_or_create_scene(
    spec: SceneSpec, out_root: Path, options: dict[str, Any], scene_root: Path | None = None, record: dict | None = None
) -> SceneDir:
    """The scene folder for spec (OUT/CATEGORY/SCENE unless scene_root is given), (re)writing
    scene.json. `record` is describe_source's, when the caller already checked the source."""
    record = record or describe_source(spec.source, options["frames"])
    scene = SceneDir(Path(scene_root)) if scene_root else SceneDir.create(out_root, spec.category, spec.name)
    ensure_writable_dir(scene.root)
    meta = new_meta(spec, record, options)
    if scene.exists():
        meta["created"] = scene.read_meta().get("created", meta["created"])
    # the stages' records come from their state entries: a re-ingest keeps every one
    scene_record.write(scene, SceneState.load(scene), meta)
    return scene


def check_output_place(record: dict, scene: SceneDir, out_root: Path | None) -> None:
    """Refuse, before anything is written, a scene folder that would put the source at risk or
    overwrite what a user made: inside the source folder (a failed first run would remove
    it with its photos), or an existing folder that is not a scene and holds entries of the
    scene layout's names (frames/, images/, report/, ...)."""
    source = Path(record["path"])
    if record["kind"] == "images":
        for place, what in ((scene.root, "scene folder"), (out_root, "--out folder")):
            if place is not None and is_inside(place, source):
                raise InputError(
                    f"the {what} {place} is the source folder or lies inside it",
                    path=source,
                    hint="give an --out outside the folder of source images",
                )
    if scene.root.exists() and not scene.root.is_dir():
        raise InputError("the scene folder exists and is not a folder", path=scene.root, hint="choose another --out")
    if scene.root.is_dir() and not scene.exists():
        taken = sorted({p.name for p in scene.root.iterdir()} & (scene.layout_names() - {scene.lock_path.name}))
        if taken:
            raise InputError(
                f"the folder is not a d2p-data scene but holds {', '.join(taken)}, names a scene writes",
                path=scene.root,
                hint="give a new or empty folder with --out; nothing was changed",
            )


def ingest(
    spec: SceneSpec,
    out_root: Path,
    *,
    manifest_categories: dict | None = None,
    overrides: dict | None = None,
    force: bool = False,
    from_stage: str | None = None,
    until: str | None = None,
    scene_root: Path | None = None,
) -> IngestResult:
    """Run every available stage on one scene. The source, the options and the output place
    are checked before anything is written; a run that fails before any stage is done
    removes what it created, and nothing else."""
    options = resolve_options(
        spec.category, manifest_categories=manifest_categories, scene_options=spec.options, overrides=overrides
    )
    options = with_anonymise_flag(options, spec.anonymise)
    if until:
        stage_by_name(until)  # an unknown stage is an input error
    record = describe_source(spec.source, options["frames"])
    scene = SceneDir(Path(scene_root)) if scene_root else SceneDir.create(Path(out_root), spec.category, spec.name)
    check_output_place(record, scene, None if scene_root else Path(out_root))
    created_paths = CreatedPaths.snapshot(scene.root)
    new_scene = not scene.exists()
    try:
        ensure_writable_dir(Path(out_root))
    except BaseException:
        created_paths.remove_created()
        raise
    # A lock held by another run is refused before this run owns anything of the folder.
    with exclusive_lock(scene.lock_path, f"scene {spec.name}"):
        try:
            scene = open_or_create_scene(spec, Path(out_root), options, scene_root, record)
            select = list(STAGE_NAMES[: STAGE_NAMES.index(until) + 1] if until else STAGE_NAMES)
            outcomes = run_stages(scene, options, select=select, force=force, from_stage=from_stage)
        except BaseException as exc:
            if new_scene and not _any_stage_done(scene):
                # A scene this call created and that never finished a stage is not left behind;
                # a folder that was there before keeps everything it held.
                created_paths.remove_created()
            elif isinstance(exc, Exception):
                write_report(scene)  # where it stopped, and why, is what its report is most needed for
            raise
    write_report(scene)
    return IngestResult(scene, outcomes)


def write_report(scene: SceneDir) -> Path | None:
    """The scene's HTML report; a report that cannot be written is a warning, never the
    reason a scene fails."""

    try:
        path = render_scene(scene)
    except Exception as exc:  # noqa: BLE001
        log.warning("report: not written (%s: %s)", type(exc).__name__, exc)
        return None
    log.info("report: %s", path)
    return path


def _any_stage_done(scene: SceneDir) -> bool:
    try:
        return any(e.get("status") == "done" for e in SceneState.load(scene).stages.values())
    except InputError:
        return False
