"""Export built scenes in the layout and files the D2P reference evaluator reads, unchanged.

The layout and its names are io/reference_layout.py's (../shared/docs/formats.md has the
reference's conventions); this module fills it from built scenes.

The reference joins `path` and `work_path` with each scene's name, so every scene has a work
folder of its own (its matchers and depth inference write there too). A group is a scene's
category (`statues`, `vegetation`), as the reference's tables group by it; exporting again
merges into the JSON instead of replacing it. Paths in the JSON are relative to OUT, so an
export can be moved or shared (run the reference from OUT, or make them absolute there).
`max_pairs` is the scene's own pair setting (or --max-pairs), never less than its list when
not asked for: the reference draws again from a fixed list longer than `max_pairs`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from ._version import __version__
from .errors import InputError
from .io import colmap, pair_lists
from .io import reference_layout as layout
from .io.fsutil import atomic_write_text
from .protocol import PublishedLayout
from .scene import SceneDir, find_scene_dirs


def _scene_dirs(dataset: Path) -> list[SceneDir]:
    found = find_scene_dirs(dataset)
    if not found:
        raise InputError("holds no scene folders", path=dataset, hint="build scenes with 'd2p-data build' first")
    return found


def export_scene(scene: SceneDir, data_dir: Path, work_dir: Path) -> dict:
    """Write one scene's data folder and work folder (both named after the scene)."""
    for needed in (scene.images_dir, scene.sparse_dir, scene.pairs_path):
        if not needed.exists():
            raise InputError(f"scene is not complete: {needed.name} is missing", path=scene.root,
                             hint="run the pairs stage (ingest) first")
    name = scene.name
    if data_dir.exists():
        shutil.rmtree(data_dir)
    shutil.copytree(scene.images_dir, PublishedLayout(data_dir).images_dir)
    shutil.copytree(scene.sparse_dir, PublishedLayout(data_dir).sparse_dir)
    recon = colmap.read_model(scene.sparse_dir)
    posed = dict(sorted(colmap.posed_images(recon).items()))
    work_dir.mkdir(parents=True, exist_ok=True)
    cameras = {n: (img.pinhole_K(scene.sparse_dir), (img.width, img.height), img.R, img.t) for n, img in posed.items()}
    layout.write_poses_h5(work_dir / layout.poses_h5_name(name), cameras,
                          {"tool": f"d2p-data {__version__}", "scene": name})
    image_list = "".join(f"{layout.image_key(n)}\n" for n in posed)
    pairs = pair_lists.read_pairs(scene.pairs_path)  # in the order drawn
    pair_list = pair_lists.reference_pairs_text(pairs)
    for folder in (work_dir, data_dir):
        atomic_write_text(folder / layout.image_list_name(name), image_list)
        atomic_write_text(folder / layout.image_pairs_name(name), pair_list)
    return {"name": name, "images": len(posed), "pairs": len(pairs),
            "cameras": "shared" if len(recon.cameras) == 1 else "varying"}


def _scene_max_pairs(scene: SceneDir, listed: int) -> int:
    """The scene's own max_pairs (from the pairs stage's record); 0 (keep all) becomes the
    list's length, so the reference never draws again from a list it should take whole."""
    try:
        recorded = int(json.loads(scene.pairs_json_path.read_text(encoding="utf-8"))["options"]["max_pairs"])
    except (OSError, ValueError, KeyError, TypeError):
        recorded = 0
    return recorded if recorded > 0 else listed


def export_reference(dataset: Path, out: Path, *, group: str | None = None,
                     max_pairs: int | None = None) -> list[str]:
    """Export every scene under its category's group (or `group` for all), merging into an
    existing OUT/d2p_benchmark.json."""
    scenes = _scene_dirs(Path(dataset))
    out = Path(out)
    config_path = out / layout.CONFIG_FILE
    config = _read_config(config_path)
    lines = []
    for scene in scenes:
        name_of_group = group or scene.read_meta().get("category") or "d2p"
        data_dir, work_dir = layout.scene_paths(out, name_of_group, scene.name)
        info = export_scene(scene, data_dir, work_dir)
        entry = config.setdefault(name_of_group, {})
        entry.update({"single_scene_subsets": True, "path": f"data/{name_of_group}",
                      "work_path": f"work/{name_of_group}"})
        limit = max_pairs if max_pairs else _scene_max_pairs(scene, info["pairs"])
        entry.setdefault("subsets", {})[info["name"]] = {"max_pairs": limit, "cameras": info["cameras"]}
        lines.append(f"{name_of_group}/{info['name']}: {info['images']} images, {info['pairs']} pairs, "
                     f"{info['cameras']} camera" + (f" (the reference draws {limit} of them)"
                                                    if limit < info["pairs"] else ""))
    for entry in config.values():
        entry["subsets"] = dict(sorted(entry.get("subsets", {}).items()))
    atomic_write_text(config_path, json.dumps(dict(sorted(config.items())), indent=2) + "\n")
    lines.append(f"benchmark config: {config_path} (paths relative to {out})")
    return lines


def _read_config(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"the existing benchmark config is not JSON ({exc})", path=path,
                         hint="move it away, or export into another --out") from None
    if not isinstance(config, dict) or not all(isinstance(v, dict) for v in config.values()):
        raise InputError("the existing benchmark config is not a mapping of groups", path=path)
    return config
