"""Export scenes in the layout and files the D2P reference evaluator reads, unchanged.

Layout written under OUT (../shared/docs/formats.md has the reference's conventions):

    OUT/d2p_benchmark.json      {"<group>": {"single_scene_subsets": true, "path": "data/<group>",
                                             "work_path": "work/<group>", "subsets": {"<scene>": {...}}}}
    OUT/data/<group>/<scene>/images/<frame>     undistorted images
    OUT/data/<group>/<scene>/sparse/*.bin       PINHOLE model (cameras, images, points3D, ...)
    OUT/data/<group>/<scene>/<scene>_image_list.txt, <scene>_image_pairs.txt   the fixed pair list
    OUT/work/<group>/<scene>/<scene>.h5         per image key: _R, _T, _K, _size, _K_orig, _size_orig
    OUT/work/<group>/<scene>/<scene>_image_list.txt    one image key per line
    OUT/work/<group>/<scene>/<scene>_image_pairs.txt   'key1,key2' per line, in the order drawn

The reference joins `path` and `work_path` with each scene's name, so every scene has a work
folder of its own (its matchers and depth inference write there too). A group is a scene's
category (`statues`, `vegetation`), as the reference's tables group by it; exporting again
merges into the JSON instead of replacing it. Paths in the JSON are relative to OUT, so an
export can be moved or shared (run the reference from OUT, or make them absolute there).
`max_pairs` is the scene's own pair setting (or --max-pairs), never less than its list when
not asked for: the reference draws again from a fixed list longer than `max_pairs`.

Image keys use Windows separators (`images\\frame_00012.jpg`), as the reference builds them
with ntpath; its readers convert them back with PureWindowsPath.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path, PureWindowsPath

import numpy as np

from . import __version__
from .errors import InputError
from .io import colmap
from .io.fsutil import atomic_write_text
from .scene import SceneDir
from .stages.pairs import read_pairs


def image_key(name: str) -> str:
    return str(PureWindowsPath("images", name))


def _scene_dirs(dataset: Path) -> list[SceneDir]:
    if (dataset / "scene.json").is_file():
        return [SceneDir(dataset)]
    found = [SceneDir(p.parent) for p in sorted(dataset.glob("*/*/scene.json"))]
    if not found:
        raise InputError("holds no scene folders", path=dataset, hint="build scenes with 'd2p-data build' first")
    return found


def reference_paths(out: Path, group: str, scene: str) -> tuple[Path, Path]:
    """(data folder, work folder) of one scene in the reference layout under `out`."""
    return out / "data" / group / scene, out / "work" / group / scene


def export_scene(scene: SceneDir, data_dir: Path, work_dir: Path) -> dict:
    """Write one scene's data folder and work folder (both named after the scene)."""
    import h5py
    for needed in (scene.images_dir, scene.sparse_dir, scene.pairs_path):
        if not needed.exists():
            raise InputError(f"scene is not complete: {needed.name} is missing", path=scene.root,
                             hint="run the pairs stage (ingest) first")
    name = scene.name
    if data_dir.exists():
        shutil.rmtree(data_dir)
    shutil.copytree(scene.images_dir, data_dir / "images")
    shutil.copytree(scene.sparse_dir, data_dir / "sparse")
    recon = colmap.read_model(scene.sparse_dir)
    keys = []
    work_dir.mkdir(parents=True, exist_ok=True)
    h5_path = work_dir / f"{name}.h5"
    tmp = h5_path.with_suffix(".h5.tmp")
    with h5py.File(tmp, "w") as fh:
        for image_id in sorted(recon.reg_image_ids(), key=lambda i: recon.image(i).name):
            image = recon.image(image_id)
            camera = image.camera
            fx, fy, cx, cy = camera.params
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
            size = np.array([camera.width, camera.height], np.int64)
            pose = image.cam_from_world()
            key = image_key(image.name)
            keys.append(key)
            fh.create_dataset(f"{key}_R", data=pose.rotation.matrix())
            fh.create_dataset(f"{key}_T", data=np.asarray(pose.translation))
            fh.create_dataset(f"{key}_K", data=K)
            fh.create_dataset(f"{key}_size", data=size)
            fh.create_dataset(f"{key}_K_orig", data=K)
            fh.create_dataset(f"{key}_size_orig", data=size)
        meta = fh.create_group("metadata")
        meta.attrs["tool"] = f"d2p-data {__version__}"
        meta.attrs["scene"] = name
        fh.create_group("completed")
    tmp.replace(h5_path)
    image_list = "".join(f"{k}\n" for k in keys)
    pairs = read_pairs(scene.pairs_path)  # in the order drawn
    pair_list = "".join(f"{image_key(a)},{image_key(b)}\n" for a, b in pairs)
    for folder in (work_dir, data_dir):
        atomic_write_text(folder / f"{name}_image_list.txt", image_list)
        atomic_write_text(folder / f"{name}_image_pairs.txt", pair_list)
    cameras = "shared" if len(recon.cameras) == 1 else "varying"
    return {"name": name, "images": len(keys), "pairs": len(pairs), "cameras": cameras}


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
    config_path = out / "d2p_benchmark.json"
    config = _read_config(config_path)
    lines = []
    for scene in scenes:
        name_of_group = group or scene.read_meta().get("category") or "d2p"
        data_dir, work_dir = reference_paths(out, name_of_group, scene.name)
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
