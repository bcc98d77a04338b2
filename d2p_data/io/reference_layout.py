"""The D2P reference evaluator's layout: its names and HDF5 conventions, in one place.

(../shared/docs/formats.md.) `reference_export` writes it, d2p_eval reads it:

    OUT/d2p_benchmark.json                      groups -> data/work folders and subsets
    OUT/data/<group>/<scene>/images, sparse/    the scene (D2P published layout)
    OUT/data|work/<group>/<scene>/<scene>_image_list.txt    one image key per line
    OUT/data|work/<group>/<scene>/<scene>_image_pairs.txt   'key1,key2' per line (pair_lists)
    OUT/work/<group>/<scene>/<scene>.h5         per image key: _R, _T, _K, _size, _K_orig, _size_orig
    <matches>.h5                                per pair: '<key1>-<key2>' rows [x1, y1, x2, y2(, score)]
    <scene>_depth_<method>.h5                   per image: '<key>_depth'

Image keys use Windows separators (`images\\frame_00012.jpg`), as the reference builds them
with ntpath; its readers convert them back with PureWindowsPath. Files written by other tools
spell keys `images/<name>` or `<name>`: readers try every spelling (`key_spellings`).
"""

from __future__ import annotations

from pathlib import Path, PureWindowsPath

from ..errors import InputError
from ..protocol import IMAGES_DIR
from .fsutil import require_regular_file

CONFIG_FILE = "d2p_benchmark.json"
POSE_SUFFIXES = ("_R", "_T", "_K", "_size", "_K_orig", "_size_orig")
DEPTH_SUFFIX = "_depth"


def image_key(name: str) -> str:
    return str(PureWindowsPath(IMAGES_DIR, name))


def key_name(key: str) -> str:
    """The image name a key (any of its spellings) stands for."""
    return PureWindowsPath(key).name


def key_spellings(name: str) -> list[str]:
    """The keys an image may go by in files the reference or other tools wrote, ours first."""
    return [image_key(name), f"{IMAGES_DIR}/{name}", name]


def scene_paths(out: Path, group: str, scene: str) -> tuple[Path, Path]:
    """(data folder, work folder) of one scene in the layout under `out`."""
    return Path(out) / "data" / group / scene, Path(out) / "work" / group / scene


def image_list_name(scene: str) -> str:
    return f"{scene}_image_list.txt"


def image_pairs_name(scene: str) -> str:
    return f"{scene}_image_pairs.txt"


def poses_h5_name(scene: str) -> str:
    return f"{scene}.h5"


def depth_h5_pattern(scene: str) -> str:
    """Glob of a scene's depth files in a method folder."""
    return f"{scene}_depth_*.h5"


def pair_dataset_name(a: str, b: str) -> str:
    return f"{image_key(a)}-{image_key(b)}"


def pair_dataset(fh, a: str, b: str):
    """The dataset holding pair (a, b) in an open matches file under any key spelling, and
    whether it is stored as b-a; (None, False) when it holds none."""
    for ka in key_spellings(a):
        for kb in key_spellings(b):
            for name, swapped in ((f"{ka}-{kb}", False), (f"{kb}-{ka}", True)):
                if name in fh:
                    return fh[name], swapped
    return None, False


def depth_dataset(fh, name: str):
    """An image's depth dataset in an open depth file under any key spelling (also the bare
    stem), or None."""
    for key in (*key_spellings(name)[::2], PureWindowsPath(name).stem):
        if f"{key}{DEPTH_SUFFIX}" in fh:
            return fh[f"{key}{DEPTH_SUFFIX}"]
    return None


def is_per_image_dataset(name: str) -> bool:
    """A scene file's ('<key>_R', ...) or a depth file's dataset: never a pair's matches."""
    return name.endswith((*POSE_SUFFIXES, DEPTH_SUFFIX))


def _write_h5(path: Path, datasets, attrs: dict) -> None:
    """A reference-layout HDF5 file, written to a temp name and renamed: the datasets in the
    order given, `attrs` in its `metadata` group, and the `completed` group its readers expect."""
    import h5py

    tmp = path.with_suffix(".h5.tmp")
    with h5py.File(tmp, "w") as fh:
        for name, data in datasets:
            fh.create_dataset(name, data=data)
        meta = fh.create_group("metadata")
        for k, v in attrs.items():
            meta.attrs[k] = v
        fh.create_group("completed")
    tmp.replace(path)


def write_poses_h5(path: Path, cameras: dict[str, tuple], attrs: dict[str, str]) -> None:
    """The scene file: for each image name (K, size, R, t) under its key, the original
    intrinsics equal to the undistorted ones (a D2P scene is published undistorted)."""
    import numpy as np

    def datasets():
        for name, (K, size, R, t) in cameras.items():
            K, size = np.asarray(K, np.float64), np.asarray(size, np.int64)
            for suffix, data in zip(POSE_SUFFIXES, (np.asarray(R), np.asarray(t), K, size, K, size)):
                yield f"{image_key(name)}{suffix}", data

    _write_h5(path, datasets(), attrs)


def write_matches_h5(path: Path, matches: dict, attrs: dict) -> None:
    """A matches file: float32 rows [x1, y1, x2, y2] per pair, `attrs` in its metadata group."""
    import numpy as np

    _write_h5(
        path, ((pair_dataset_name(a, b), np.asarray(m).astype(np.float32)) for (a, b), m in matches.items()), attrs
    )


# No matcher gives more correspondences than this for one pair (D2P uses at most 2048; SIFT at
# 8192 features at most 8192): a file declaring more is refused from its header.
MAX_MATCH_ROWS = 1 << 20


def open_h5(path: Path, what: str):
    """An HDF5 file of the user's, opened for reading: a FIFO, device or link to one is refused
    before open() (it would block or never end), a file that is not HDF5 is one input error."""
    import h5py

    require_regular_file(path, what)
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(
            f"is not a readable HDF5 file ({str(exc).split('(')[0].strip() or exc})",
            path=path,
            hint=f"write the {what} with h5py (docs/eval.md)",
        ) from None


def read_matches_h5(path: Path, pairs: list[tuple[str, str]], sizes: dict[str, tuple[int, int]] | None = None) -> dict:
    """(name1, name2) -> (N, 4) float64 [x1, y1, x2, y2] for every pair, whichever key spelling
    and order the file uses (a score column is dropped); an input error for a missing pair, a
    dataset of another shape or size (checked from its header, before it is read) and, with
    the images' sizes (w, h), for a match outside its image."""
    import numpy as np

    out = {}
    with open_h5(path, "matches file") as fh:
        for a, b in pairs:
            dataset, swapped = pair_dataset(fh, a, b)
            if dataset is None:
                raise InputError(
                    f"holds no matches for pair {a} {b}",
                    path=path,
                    hint="datasets must be named '<key1>-<key2>' with keys like images\\name.jpg",
                )
            shape = getattr(dataset, "shape", None)
            if shape is None or len(shape) != 2 or shape[1] not in (4, 5):
                raise InputError(f"matches of {a} {b} have shape {shape}, expected (N, 4) or (N, 5)", path=path)
            limit = MAX_MATCH_ROWS
            if sizes is not None and a in sizes and b in sizes:
                limit = min(limit, *(w * h for w, h in (sizes[a], sizes[b])))
            if shape[0] > limit:
                raise InputError(
                    f"declares {shape[0]} matches for pair {a} {b}, more than the {limit} its images' "
                    "pixels (or any matcher) can give",
                    path=path,
                )
            m = np.asarray(dataset, dtype=np.float64)
            m = m[:, [2, 3, 0, 1]] if swapped else m[:, :4]
            if sizes is not None and a in sizes and b in sizes and len(m):
                (w1, h1), (w2, h2) = sizes[a], sizes[b]
                inside = (
                    np.isfinite(m).all(axis=1)
                    & (m[:, 0] >= 0)
                    & (m[:, 0] <= w1)
                    & (m[:, 1] >= 0)
                    & (m[:, 1] <= h1)
                    & (m[:, 2] >= 0)
                    & (m[:, 2] <= w2)
                    & (m[:, 3] >= 0)
                    & (m[:, 3] <= h2)
                )
                if not inside.all():
                    row = m[np.flatnonzero(~inside)[0]]
                    raise InputError(
                        f"{int((~inside).sum())} matches of pair {a} {b} lie outside their images "
                        f"({w1}x{h1}, {w2}x{h2}), e.g. [{', '.join(f'{v:g}' for v in row)}]",
                        path=path,
                        hint="matches are pixel coordinates [x1, y1, x2, y2] in the undistorted images",
                    )
            out[(a, b)] = m
    return out
