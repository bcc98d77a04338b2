"""An export read the way the reference evaluator reads it (docs/formats.md): for the tests
that check the export and the names that go through it."""

from __future__ import annotations

import json
from pathlib import Path, PureWindowsPath


def reference_scenes(root: Path, config_name: str = "d2p_benchmark.json") -> dict:
    """Load an export as the reference evaluator's documented data path does (formats.md),
    nothing more: the config's groups, `path` / `work_path` joined with each scene name, the
    fixed image and pair lists split the way it splits them, the GT h5 read by key."""
    import h5py

    config = json.loads((root / config_name).read_text())
    scenes = {}
    for group, entry in config.items():
        assert entry["single_scene_subsets"] is True
        for name, subset in entry["subsets"].items():
            data, work = root / entry["path"] / name, root / entry["work_path"] / name
            keys = (work / f"{name}_image_list.txt").read_text().splitlines()
            pairs = []
            for line in (work / f"{name}_image_pairs.txt").read_text().splitlines():
                a, b = line.split(",")  # the reference unpacks exactly two keys
                pairs.append((a, b))
            with h5py.File(work / f"{name}.h5", "r") as fh:
                gt = {k: {f: fh[f"{k}_{f}"][()] for f in ("R", "T", "K", "size", "K_orig", "size_orig")} for k in keys}
                assert "completed" in fh
            for key in keys:
                assert (data / Path(PureWindowsPath(key))).is_file(), key
            assert all(a in gt and b in gt for a, b in pairs)
            assert (data / "sparse" / "images.bin").is_file()
            assert (data / f"{name}_image_pairs.txt").read_text() == (work / f"{name}_image_pairs.txt").read_text()
            scenes[(group, name)] = {
                "data": data,
                "work": work,
                "keys": keys,
                "pairs": pairs,
                "gt": gt,
                "max_pairs": subset["max_pairs"],
                "cameras": subset["cameras"],
            }
    return scenes
