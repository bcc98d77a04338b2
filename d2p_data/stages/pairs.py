"""pairs: image pairs with at least 10% visual overlap, sampled as the D2P reference does.

Reads: sparse_dir. Writes: pairs_path (and pairs_json_path with each pair's overlap).

The rule (../shared/docs/formats.md, from the reference code): for every unordered pair of
registered images, the co-visible 3D points are those observed in both. A pair is valid when
it has at least `min_covisible` of them and `overlap` = min over the two images of (area of
the bounding box of the co-visible observations / image area) is at least `min_overlap`.
When there are more valid pairs than `max_pairs`, `max_pairs` are drawn without replacement
with weights 1 / (freq(i) + freq(j)), freq = the number of valid pairs an image is in, by
numpy's legacy RandomState(seed) as the reference's np.random.seed(100) + np.random.choice,
and kept in the order drawn. Pairs are enumerated in image-id order, as
itertools.combinations over the model's images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import colmap
from ..io.fsutil import atomic_write_json, atomic_write_text
from ..log import get_logger, progress
from ..scene import SceneDir
from .base import StageResult

log = get_logger(__name__)
VERSION = 2


@dataclass(frozen=True, kw_only=True)
class PairsOptions:
    max_pairs: int = 250
    """Most pairs per scene (the D2P benchmark uses 250); 0 keeps every valid pair."""
    min_overlap: float = 0.1
    """Least visual overlap: bounding-box area of co-visible points over image area, the smaller of the two images."""
    min_covisible: int = 20
    """Least number of 3D points seen in both images."""
    seed: int = 100
    """Seed of the weighted sampling (the reference's default)."""

    def __post_init__(self) -> None:
        if self.max_pairs < 0 or self.min_covisible < 2 or not 0 <= self.min_overlap <= 1:
            raise ValueError("max_pairs >= 0, min_covisible >= 2 and min_overlap in [0, 1]")


@dataclass(frozen=True)
class Observations:
    """Every observation of a model as flat arrays, sorted by image index."""

    names: list[str]
    sizes: np.ndarray  # (N, 2) width, height
    image: np.ndarray  # (M,) image index
    point: np.ndarray  # (M,) dense point index
    xy: np.ndarray  # (M, 2)
    num_points: int


def observations(recon) -> Observations:
    image_ids = sorted(recon.reg_image_ids())
    point_index = {pid: k for k, pid in enumerate(sorted(recon.point3D_ids()))}
    names, sizes, img, pts, xy = [], [], [], [], []
    for n, image_id in enumerate(image_ids):
        image = recon.image(image_id)
        names.append(image.name)
        sizes.append((image.camera.width, image.camera.height))
        seen = {}
        for p in image.get_observation_points2D():  # only keypoints with a 3D point
            seen[point_index[p.point3D_id]] = p.xy  # one observation per point, as a dict does
        img.extend([n] * len(seen))
        pts.extend(seen.keys())
        xy.extend(seen.values())
    return Observations(names, np.array(sizes, np.float64).reshape(-1, 2), np.array(img, np.int64),
                        np.array(pts, np.int64), np.array(xy, np.float64).reshape(-1, 2), len(point_index))


def covisibility(obs: Observations, min_covisible: int, min_overlap: float):
    """Every pair (i < j) that shares at least one point, with its co-visible count and overlap.

    Works over tracks, not pairs: each point contributes every pair of the images observing
    it (sum of track length squared, small for SfM tracks), then one sort by pair groups the
    contributions and `reduceat` gives counts and bounding boxes in both images."""
    n = len(obs.names)
    order = np.lexsort((obs.image, obs.point))  # by point, then image
    img, pts, xy = obs.image[order], obs.point[order], obs.xy[order]
    cut = np.r_[0, np.flatnonzero(np.diff(pts)) + 1, pts.size]
    lengths = np.diff(cut)
    keys, xy_a, xy_b = [], [], []
    for length in progress(np.unique(lengths[lengths >= 2]), desc="pairs", unit="track length"):
        starts = cut[:-1][lengths == length]
        rows = starts[:, None] + np.arange(length)  # (tracks, length) observation indices
        a, b = np.triu_indices(length, 1)
        first, second = rows[:, a].ravel(), rows[:, b].ravel()
        keys.append(img[first] * n + img[second])
        xy_a.append(xy[first])
        xy_b.append(xy[second])
    if not keys:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, np.zeros(0)
    key = np.concatenate(keys)
    by_pair = np.argsort(key, kind="stable")
    key = key[by_pair]
    xy_a, xy_b = np.concatenate(xy_a)[by_pair], np.concatenate(xy_b)[by_pair]
    group = np.r_[0, np.flatnonzero(np.diff(key)) + 1]
    count = np.diff(np.r_[group, key.size])
    i, j = key[group] // n, key[group] % n
    area_i = _bbox_area(xy_a, group) / np.prod(obs.sizes[i], axis=1)
    area_j = _bbox_area(xy_b, group) / np.prod(obs.sizes[j], axis=1)
    overlap = np.where(count >= 2, np.minimum(area_i, area_j), 0.0)
    return i, j, count, overlap  # sorted by (i, j): itertools.combinations order


def _bbox_area(xy: np.ndarray, cut: np.ndarray) -> np.ndarray:
    lo = np.minimum.reduceat(xy, cut, axis=0)
    hi = np.maximum.reduceat(xy, cut, axis=0)
    return np.prod(hi - lo, axis=1)


def sample_pairs(i: np.ndarray, j: np.ndarray, num_images: int, max_pairs: int, seed: int) -> np.ndarray:
    """Indices of the valid pairs to keep, in the order they are drawn (as the reference keeps
    them: its `--first N` takes the first N drawn), balanced by 1 / (freq(i) + freq(j))."""
    if max_pairs == 0 or i.size <= max_pairs:
        return np.arange(i.size)
    freq = np.bincount(i, minlength=num_images) + np.bincount(j, minlength=num_images)
    weights = 1.0 / (freq[i] + freq[j])
    weights /= weights.sum()
    return np.random.RandomState(seed).choice(i.size, size=max_pairs, replace=False, p=weights)


def redraw(pairs: list[tuple[str, str]], max_pairs: int, seed: int = 100) -> list[tuple[str, str]]:
    """A fixed pair list longer than max_pairs, drawn down as the reference draws from it:
    the same weighted draw, with frequencies counted over the list."""
    if max_pairs == 0 or len(pairs) <= max_pairs:
        return list(pairs)
    index = {name: k for k, name in enumerate(sorted({n for pair in pairs for n in pair}))}
    i = np.array([index[a] for a, _ in pairs])
    j = np.array([index[b] for _, b in pairs])
    return [pairs[k] for k in sample_pairs(i, j, len(index), max_pairs, seed)]


@dataclass(frozen=True)
class Selection:
    """The pairs a model yields under the rule: indices into Observations.names, sampled."""

    image1: np.ndarray
    image2: np.ndarray
    covisible: np.ndarray
    overlap: np.ndarray
    num_valid: int


def select_pairs(obs: Observations, opts: PairsOptions) -> Selection:
    """Valid pairs (co-visible points and overlap), then the weighted draw down to max_pairs."""
    i, j, count, overlap = covisibility(obs, opts.min_covisible, opts.min_overlap)
    valid = (count >= opts.min_covisible) & (overlap >= opts.min_overlap)
    vi, vj, vc, vo = i[valid], j[valid], count[valid], overlap[valid]
    keep = sample_pairs(vi, vj, len(obs.names), opts.max_pairs, opts.seed)
    return Selection(vi[keep], vj[keep], vc[keep], vo[keep], int(valid.sum()))


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.pairs_path, scene.pairs_json_path]


def run(scene: SceneDir, opts: PairsOptions) -> StageResult:
    recon = colmap.read_model(scene.sparse_dir)
    obs = observations(recon)
    sel = select_pairs(obs, opts)
    records = [{"image1": obs.names[a], "image2": obs.names[b], "covisible": int(c), "overlap": round(float(o), 6)}
               for a, b, c, o in zip(sel.image1, sel.image2, sel.covisible, sel.overlap)]
    atomic_write_text(scene.pairs_path, "".join(f"{r['image1']} {r['image2']}\n" for r in records))
    atomic_write_json(scene.pairs_json_path, {"options": {"max_pairs": opts.max_pairs,
                      "min_overlap": opts.min_overlap, "min_covisible": opts.min_covisible, "seed": opts.seed},
                      "valid_pairs": sel.num_valid, "pairs": records})
    stats = {"images": len(obs.names), "valid_pairs": sel.num_valid, "pairs": len(records),
             "median_overlap": round(float(np.median(sel.overlap)), 4) if len(records) else 0.0}
    log.info("pairs: %d valid pairs, kept %d", stats["valid_pairs"], stats["pairs"])
    if not records:
        return StageResult("rejected", stats, f"no image pair has {opts.min_overlap:.0%} overlap and "
                           f"{opts.min_covisible} co-visible points")
    return StageResult("done", stats)


def read_pairs(path: Path) -> list[tuple[str, str]]:
    pairs = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            a, b = line.split()
            pairs.append((a, b))
    return pairs
