"""Export built scenes in the layout and files the D2P reference evaluator reads, unchanged
(`d2p-eval export`: the evaluator owns it, as the matches it writes are its own).

The layout and its names are io/reference_layout.py's (../shared/docs/formats.md has the
reference's conventions); this module fills it from built scenes.

The reference joins `path` and `work_path` with each scene's name, so every scene has a work
folder of its own (its matchers and depth inference write there too). A group is a scene's
category (`statues`, `vegetation`), as the reference's tables group by it; exporting again
merges into the JSON instead of replacing it. Paths in the JSON are relative to OUT, so an
export can be moved or shared (run the reference from OUT, or make them absolute there).

What the export owns is recorded in OUT/.d2p-export.json: for every `<group>/<scene>` the scene
folder it came from and a digest of its published content. Nothing is written or removed
outside OUT; a folder in OUT is replaced only when the record says this tool wrote it; a scene
lives in one group (exported under another, it moves); when a scene's content changed, the
reference's derived files in its work folder (matches, depth, results) are removed, or the
reference would report the old scene's results ("already available ... Skipping").

The pair list written is the one the reference evaluates: the scene's list, drawn down to
`--max-pairs` by the draw `d2p-eval --max-pairs` makes (protocol.redraw), with `max_pairs` in
the JSON equal to its length, so the reference takes the list whole.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from d2p_data import protocol
from d2p_data._version import __version__
from d2p_data.errors import InputError
from d2p_data.io import colmap, pair_lists
from d2p_data.io import reference_layout as layout
from d2p_data.io.fsutil import atomic_write_json, atomic_write_text, is_inside, is_regular_file, remove_path
from d2p_data.io.hashing import sha256_file
from d2p_data.protocol import PublishedLayout
from d2p_data.scene import SceneDir, check_name, find_scene_dirs, read_json_file

from .reference_matches import MatchesSource

RECORD_FILE = ".d2p-export.json"
RECORD_SCHEMA = 1


def _scene_dirs(dataset: Path) -> list[SceneDir]:
    found = find_scene_dirs(dataset)
    if not found:
        raise InputError("holds no scene folders", path=dataset, hint="build scenes with 'd2p-data build' first")
    return found


def content_digest(scene: SceneDir) -> str:
    """sha256 over the published files the reference reads (images, model, pairs)."""
    digest = hashlib.sha256()
    files = sorted(p for folder in (scene.images_dir, scene.sparse_dir) for p in folder.rglob("*") if p.is_file())
    for path in [*files, scene.pairs_path]:
        digest.update(f"{path.relative_to(scene.root).as_posix()} {sha256_file(path)}\n".encode())
    return digest.hexdigest()


def exported_pairs(scene: SceneDir, max_pairs: int | None) -> list[tuple[str, str]]:
    """The scene's pairs in the order drawn, drawn down to max_pairs as d2p-eval draws them."""
    pairs = pair_lists.read_pairs(scene.pairs_path)
    return protocol.redraw(pairs, max_pairs) if max_pairs else pairs


def export_scene(scene: SceneDir, data_dir: Path, work_dir: Path, pairs: list[tuple[str, str]]) -> dict:
    """Write one scene's data folder and work folder (both named after the scene)."""
    name = scene.name
    if data_dir.exists():
        shutil.rmtree(data_dir)  # the export's own (the caller checked the record)
    shutil.copytree(scene.images_dir, PublishedLayout(data_dir).images_dir)
    shutil.copytree(scene.sparse_dir, PublishedLayout(data_dir).sparse_dir)
    recon = colmap.read_model(scene.sparse_dir)
    posed = dict(sorted(colmap.posed_images(recon).items()))
    work_dir.mkdir(parents=True, exist_ok=True)
    cameras = {n: (img.pinhole_K(scene.sparse_dir), (img.width, img.height), img.R, img.t) for n, img in posed.items()}
    layout.write_poses_h5(
        work_dir / layout.poses_h5_name(name), cameras, {"tool": f"d2p-data {__version__}", "scene": name}
    )
    image_list = "".join(f"{layout.image_key(n)}\n" for n in posed)
    pair_list = pair_lists.reference_pairs_text(pairs)
    for folder in (work_dir, data_dir):
        atomic_write_text(folder / layout.image_list_name(name), image_list)
        atomic_write_text(folder / layout.image_pairs_name(name), pair_list)
    return {
        "name": name,
        "images": len(posed),
        "pairs": len(pairs),
        "cameras": "shared" if len(recon.cameras) == 1 else "varying",
    }


def _check_complete(scene: SceneDir) -> None:
    """Every file the export copies or reads is there and a regular file, before anything is
    written: a FIFO among the images would block the copy, a link would copy what it points to."""
    for needed in (scene.images_dir, scene.sparse_dir, scene.pairs_path):
        if not needed.exists():
            raise InputError(
                f"scene is not complete: {needed.name} is missing",
                path=scene.root,
                hint="run the pairs stage (ingest) first",
            )
    entries = [p for folder in (scene.images_dir, scene.sparse_dir) for p in sorted(folder.rglob("*"))]
    for path in [*entries, scene.pairs_path]:
        if path.is_symlink() or not (path.is_dir() or is_regular_file(path)):
            raise InputError(
                "is not a regular file (a link, FIFO, socket or device): the export copies only a scene's own files",
                path=path,
                hint="replace it with the file it stands for, or rebuild the scene",
            )


def _check_out(out: Path, dataset: Path, scenes: list[SceneDir]) -> None:
    """OUT is neither the dataset, nor inside it or one of its scenes, nor around them."""
    for place in [dataset, *(s.root for s in scenes)]:
        if is_inside(out, place) or is_inside(place, out):
            raise InputError(
                f"--out {out} and the dataset {place} overlap: the export would write into "
                "(or replace) the built scenes",
                path=out,
                hint="export into a folder of its own",
            )
    if out.exists() and not out.is_dir():
        raise InputError("--out exists and is not a folder", path=out)
    if (
        out.is_dir()
        and any(out.iterdir())
        and not (out / RECORD_FILE).is_file()
        and not (out / layout.CONFIG_FILE).is_file()
    ):
        raise InputError(
            "--out is a folder that holds no export of d2p-data; it is left as it is",
            path=out,
            hint="give a new or empty folder, or an earlier export",
        )


def _read_record(out: Path) -> dict[str, dict]:
    path = out / RECORD_FILE
    if not path.is_file():
        return {}
    data = read_json_file(path, "export record", hint="move it away, or export into another --out")
    scenes = data.get("scenes") if isinstance(data, dict) else None
    if not isinstance(scenes, dict) or not all(isinstance(v, dict) for v in scenes.values()):
        raise InputError(
            "the export record is not a mapping of scenes", path=path, hint="move it away, or export into another --out"
        )
    return scenes


def _plan(scenes: list[SceneDir], group: str | None, record: dict, config: dict) -> dict[str, SceneDir]:
    """`<group>/<scene>` -> the scene to export there; every name checked, every collision refused."""
    planned: dict[str, SceneDir] = {}
    for scene in scenes:
        check_name("scene", scene.name)
        name_of_group = (
            check_name("group", group)
            if group is not None
            else check_name("category", scene.read_meta().get("category") or "d2p")
        )
        key = f"{name_of_group}/{scene.name}"
        if key in planned:
            raise InputError(
                f"two scenes named {scene.name} would both be group {name_of_group}'s "
                f"({planned[key].root} and {scene.root})",
                path=scene.root,
                hint="export them in separate groups (leave --group out: each scene's category)",
            )
        source = str(scene.root.resolve())
        owner = record.get(key, {}).get("source")
        if owner is not None and owner != source:
            raise InputError(
                f"the export already holds {key}, exported from {owner}",
                path=scene.root,
                hint="export this scene into another --out or --group",
            )
        if owner is None and scene.name in (config.get(name_of_group) or {}).get("subsets", {}):
            raise InputError(
                f"the benchmark config already lists {key}, and the export record does not say d2p-data wrote it",
                path=scene.root,
                hint="export into another --out",
            )
        planned[key] = scene
    return planned


def _remove_entry(out: Path, key: str, config: dict) -> None:
    name_of_group, name = key.split("/")
    for folder in layout.scene_paths(out, name_of_group, name):
        if folder.exists():
            remove_path(folder)
        if folder.parent.is_dir() and not any(folder.parent.iterdir()):
            folder.parent.rmdir()  # the group's folder, made by the export, now empty
    entry = config.get(name_of_group)
    if entry is not None:
        entry.get("subsets", {}).pop(name, None)
        if not entry.get("subsets"):
            del config[name_of_group]


def _clear_derived(work_dir: Path, name: str) -> int:
    """Remove everything in a scene's work folder that the export does not write itself."""
    ours = {layout.poses_h5_name(name), layout.image_list_name(name), layout.image_pairs_name(name)}
    stale = [p for p in work_dir.iterdir() if p.name not in ours] if work_dir.is_dir() else []
    for path in stale:
        remove_path(path)
    return len(stale)


def export_reference(
    dataset: Path, out: Path, *, group: str | None = None, max_pairs: int | None = None, matches: str | None = None
) -> list[str]:
    """Export every scene under its category's group (or `group` for all), merging into an
    existing OUT/d2p_benchmark.json. `matches`: a matcher of d2p-eval (computed, or reused from
    its cache under OUT) or a d2p-eval run folder whose matches are copied; either way each
    scene's work folder gets `<scene>_<matcher>.h5`, as the reference's `--matches` expects."""
    dataset, out = Path(dataset), Path(out)
    scenes = _scene_dirs(dataset)
    _check_out(out, dataset, scenes)
    for scene in scenes:
        _check_complete(scene)
    matches_source = MatchesSource.parse(matches, out) if matches else None
    config_path = out / layout.CONFIG_FILE
    config = _read_config(config_path)
    record = _read_record(out)
    planned = _plan(scenes, group, record, config)
    created = _new_paths(out, planned)
    try:
        return _export_planned(out, planned, record, config, config_path, max_pairs, matches_source)
    except BaseException:
        # remove what this run made, and only that: a rerun then starts from what was there
        for path in reversed(created):
            if path.exists() or path.is_symlink():
                remove_path(path)
        raise


def _new_paths(out: Path, planned: dict[str, SceneDir]) -> list[Path]:
    """The folders an export would make that are not there yet, outermost first."""
    candidates = [out] + [
        folder
        for key in planned
        for scene_dir in layout.scene_paths(out, *key.split("/"))
        for folder in (scene_dir.parent.parent, scene_dir.parent, scene_dir)
    ]
    made: list[Path] = []
    for path in candidates:
        if not path.exists() and path not in made and not any(is_inside(path, m) for m in made):
            made.append(path)
    return made


def _export_planned(
    out: Path,
    planned: dict[str, SceneDir],
    record: dict,
    config: dict,
    config_path: Path,
    max_pairs: int | None,
    matches_source,
) -> list[str]:
    lines = []
    sources = {str(s.root.resolve()): key for key, s in planned.items()}
    for key in [k for k, v in record.items() if v.get("source") in sources and k not in planned]:
        _remove_entry(out, key, config)  # a scene lives in one group
        lines.append(f"{key}: moved to {sources[record.pop(key)['source']]}")
    for key, scene in planned.items():
        name_of_group = key.split("/")[0]
        data_dir, work_dir = layout.scene_paths(out, name_of_group, scene.name)
        if key not in record and (data_dir.exists() or work_dir.exists()):
            raise InputError(
                f"{data_dir if data_dir.exists() else work_dir} exists, and the export record does "
                "not say d2p-data wrote it; it is left as it is",
                path=out,
                hint="export into another --out",
            )
        digest = content_digest(scene)
        previous = record.get(key, {}).get("content_sha256")
        if previous is not None and previous != digest:
            removed = _clear_derived(work_dir, scene.name)
            lines.append(
                f"{key}: the scene changed since it was exported; removed {removed} derived files "
                "(matches, depth, results) from its work folder"
            )
        info = export_scene(scene, data_dir, work_dir, exported_pairs(scene, max_pairs))
        if matches_source is not None:
            written = matches_source.write(scene, work_dir)
            lines.append(f"{key}: matches {written.name}")
        record[key] = {"source": str(scene.root.resolve()), "content_sha256": digest}
        entry = config.setdefault(name_of_group, {})
        entry.update(
            {"single_scene_subsets": True, "path": f"data/{name_of_group}", "work_path": f"work/{name_of_group}"}
        )
        # the list written is the one to evaluate: the reference takes it whole
        entry.setdefault("subsets", {})[info["name"]] = {"max_pairs": info["pairs"], "cameras": info["cameras"]}
        lines.append(f"{key}: {info['images']} images, {info['pairs']} pairs, {info['cameras']} camera")
    for entry in config.values():
        entry["subsets"] = dict(sorted(entry.get("subsets", {}).items()))
    atomic_write_text(config_path, json.dumps(dict(sorted(config.items())), indent=2) + "\n")
    atomic_write_json(
        out / RECORD_FILE,
        {"schema": RECORD_SCHEMA, "tool": f"d2p-data {__version__}", "scenes": dict(sorted(record.items()))},
    )
    lines.append(f"benchmark config: {config_path} (paths relative to {out})")
    return lines


def _read_config(path: Path) -> dict:
    if not path.is_file():
        return {}
    config = read_json_file(path, "the existing benchmark config", hint="move it away, or export into another --out")
    if not isinstance(config, dict) or not all(isinstance(v, dict) for v in config.values()):
        raise InputError("the existing benchmark config is not a mapping of groups", path=path)
    return config
