"""Scenes in the D2P layout, whoever built them: `images/`, a PINHOLE `sparse/` model, pairs.

A scene folder holds `images/` and `sparse/` (COLMAP binary or text). Pairs come from, in this
order: `pairs.txt` (d2p-data, `name1 name2`), `<scene>_image_pairs.txt` (the reference's fixed
list, `images\\a.jpg,images\\b.jpg`), or — when neither exists — the reference sampling rule
(≥ 20 co-visible points, ≥ 10 % overlap, 250 pairs, seed 100) run on the model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path, PureWindowsPath

import numpy as np

from d2p_data.errors import InputError
from d2p_data.io import colmap

# Camera models the reference evaluator accepts as undistorted (SIMPLE_RADIAL only with k = 0).
_PINHOLE_LIKE = {"PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"}


@dataclass(frozen=True)
class EvalImage:
    name: str
    K: np.ndarray
    size: tuple[int, int]  # (width, height)
    R: np.ndarray  # world -> camera
    t: np.ndarray


@dataclass
class EvalScene:
    name: str
    category: str
    root: Path
    images: dict[str, EvalImage]
    pairs: list[tuple[str, str]]
    pairs_source: str

    @property
    def image_dir(self) -> Path:
        return self.root / "images"


def _intrinsics(img: colmap.PosedImage, path: Path) -> np.ndarray:
    p = img.params
    model = img.camera_model
    if model == "PINHOLE":
        fx, fy, cx, cy = p
    elif model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1:3]
    elif model in _PINHOLE_LIKE and not np.any(np.abs(p[3 if model.startswith(("SIMPLE", "RADIAL")) else 4:]) > 0):
        if model in ("SIMPLE_RADIAL", "RADIAL"):
            fx = fy = p[0]
            cx, cy = p[1:3]
        else:
            fx, fy, cx, cy = p[:4]
    else:
        raise InputError(f"image {img.name} has a {model} camera with distortion; the evaluator needs "
                         "undistorted (PINHOLE) scenes", path=path, hint="run 'd2p-data undistort' on the scene")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def is_scene(path: Path) -> bool:
    return (path / "sparse").is_dir() and (path / "images").is_dir()


def find_scene_dirs(dataset: Path) -> list[Path]:
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise InputError("no such dataset folder", path=dataset)
    if is_scene(dataset):
        return [dataset]
    found = sorted(p for p in dataset.glob("*") if is_scene(p))
    found += sorted(p for p in dataset.glob("*/*") if is_scene(p))
    if not found:
        raise InputError("holds no scene (a folder with images/ and sparse/)", path=dataset,
                         hint="point --dataset at a scene, a folder of scenes or a folder of categories")
    return found


def _category(root: Path, dataset: Path) -> str:
    meta = root / "scene.json"
    if meta.is_file():
        try:
            category = json.loads(meta.read_text(encoding="utf-8")).get("category")
            if category:
                return str(category)
        except (OSError, json.JSONDecodeError):
            pass
    # a folder of scenes is a category (d2p/<group>/<scene> in the reference layout); a single
    # scene takes its parent's name, as d2p-data places it under <out>/<category>/<scene>
    return root.parent.name or "all"


def _read_pairs(root: Path, name: str, images: dict[str, EvalImage]) -> tuple[list[tuple[str, str]], str]:
    ours = root / "pairs.txt"
    reference = root / f"{name}_image_pairs.txt"
    if ours.is_file():
        pairs = [tuple(line.split()) for line in ours.read_text(encoding="utf-8").splitlines() if line.strip()]
        source = "pairs.txt"
    elif reference.is_file():
        pairs = []
        for line in reference.read_text(encoding="utf-8").splitlines():
            if line.strip():
                a, b = line.strip().split(",")
                pairs.append((PureWindowsPath(a).name, PureWindowsPath(b).name))
        source = reference.name
    else:
        return [], "sampled"
    for pair in pairs:
        if len(pair) != 2 or pair[0] not in images or pair[1] not in images:
            raise InputError(f"pair {' '.join(pair)} names an image the model does not hold", path=root / source)
    return [tuple(p) for p in pairs], source


def _sample_pairs(recon) -> list[tuple[str, str]]:
    """The pairs stage's rule with its defaults, which are the reference's."""
    from d2p_data.stages.pairs import PairsOptions, observations, select_pairs
    obs = observations(recon)
    sel = select_pairs(obs, PairsOptions())
    return [(obs.names[a], obs.names[b]) for a, b in zip(sel.image1, sel.image2)]


def load_scene(root: Path, dataset: Path | None = None) -> EvalScene:
    root = Path(root)
    try:
        recon = colmap.read_model(root / "sparse")
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError on unreadable models
        raise InputError(f"cannot read the COLMAP model ({exc})", path=root / "sparse") from None
    images = {}
    for name, img in colmap.posed_images(recon).items():
        images[name] = EvalImage(name, _intrinsics(img, root / "sparse"), (img.width, img.height), img.R, img.t)
    if not images:
        raise InputError("the model has no registered image", path=root / "sparse")
    pairs, source = _read_pairs(root, root.name, images)
    if source == "sampled":
        pairs = _sample_pairs(recon)
    return EvalScene(root.name, _category(root, Path(dataset) if dataset else root.parent), root, images, pairs, source)


def relative_gt(scene: EvalScene, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    """cam_b from cam_a: R = R_b R_a^T, t = t_b - R t_a."""
    ia, ib = scene.images[a], scene.images[b]
    R = ib.R @ ia.R.T
    return R, ib.t - R @ ia.t
