"""Export scenes in the layout and files the D2P reference evaluator reads.

Layout written under OUT (see ../shared/docs/formats.md for the reference's conventions):

    OUT/d2p_benchmark.json                      {"<group>": {"single_scene_subsets": true, "path", "work_path", "subsets"}}
    OUT/data/<group>/<scene>/images/<frame>     undistorted images
    OUT/data/<group>/<scene>/sparse/*.bin       PINHOLE model (cameras, images, points3D, ...)
    OUT/data/<group>/<scene>/<scene>_image_list.txt, <scene>_image_pairs.txt   fixed pair lists
    OUT/work/<group>/<scene>.h5                 per image key: _R, _T, _K, _size, _K_orig, _size_orig
    OUT/work/<group>/<scene>_image_list.txt     one image key per line
    OUT/work/<group>/<scene>_image_pairs.txt    'key1,key2' per line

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


def export_scene(scene: SceneDir, data_dir: Path, work_dir: Path) -> dict:
    import h5py
    for needed in (scene.images_dir, scene.sparse_dir, scene.pairs_path):
        if not needed.exists():
            raise InputError(f"scene is not complete: {needed.name} is missing", path=scene.root,
                             hint="run the pairs stage (ingest) first")
    name = scene.name
    target = data_dir / name
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(scene.images_dir, target / "images")
    shutil.copytree(scene.sparse_dir, target / "sparse")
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
    pairs = read_pairs(scene.pairs_path)
    pair_list = "".join(f"{image_key(a)},{image_key(b)}\n" for a, b in pairs)
    for folder in (work_dir, target):
        atomic_write_text(folder / f"{name}_image_list.txt", image_list)
        atomic_write_text(folder / f"{name}_image_pairs.txt", pair_list)
    cameras = "shared" if len(recon.cameras) == 1 else "varying"
    return {"name": name, "images": len(keys), "pairs": len(pairs), "cameras": cameras}


def export_reference(dataset: Path, out: Path, *, group: str = "d2p", max_pairs: int = 250) -> list[str]:
    scenes = _scene_dirs(Path(dataset))
    out = Path(out).resolve()
    data_dir, work_dir = out / "data" / group, out / "work" / group
    subsets, lines = {}, []
    for scene in scenes:
        info = export_scene(scene, data_dir, work_dir)
        subsets[info["name"]] = {"max_pairs": max_pairs, "cameras": info["cameras"]}
        lines.append(f"{info['name']}: {info['images']} images, {info['pairs']} pairs, {info['cameras']} camera")
    config = {group: {"single_scene_subsets": True, "path": str(data_dir), "work_path": str(work_dir),
                      "subsets": subsets}}
    atomic_write_text(out / "d2p_benchmark.json", json.dumps(config, indent=2) + "\n")
    lines.append(f"benchmark config: {out / 'd2p_benchmark.json'}")
    return lines
