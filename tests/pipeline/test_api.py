"""The Python API of docs/api.md, on the built orbit scene: the same files and verdicts as the CLI."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

import d2p_data
import d2p_eval
from d2p_data.errors import InputError
from d2p_data.io import pair_lists
from support import REPO


def test_open_validate_and_load_a_built_scene(orbit_scene):
    scene = d2p_data.open_scene(orbit_scene.root)
    assert scene.pairs_path == orbit_scene.root / d2p_data.protocol.PAIRS_FILE
    reports = d2p_data.validate_path(scene.root)
    assert reports and all(r.passed for r in reports), [c for r in reports for c in r.checks if not c.passed]
    ev = d2p_eval.load_scene(scene.root)
    assert ev.pairs == pair_lists.read_pairs(scene.pairs_path) and ev.pairs_source == "pairs.txt"
    a, b = ev.pairs[0]
    R, t = d2p_eval.relative_pose(ev.images[a].R, ev.images[a].t, ev.images[b].R, ev.images[b].t)
    # zero to arccos's resolution at 1: sqrt(2 x 2.2e-16) rad = 1.2e-6 deg (the rounding of R^T R)
    assert d2p_eval.pose_error_deg(R, t, R, t) < 1e-5
    assert ev.images[a].K.shape == (3, 3) and ev.images[a].K[0, 0] > 0
    assert [p.name for p in d2p_eval.find_scene_dirs(scene.root)] == [scene.name]


def test_run_stages_with_options_on_top(orbit_scene, tmp_path):
    copy = tmp_path / "statues" / "orbit"
    shutil.copytree(orbit_scene.root, copy)
    scene = d2p_data.open_scene(copy)
    outcomes = d2p_data.run_stages(scene, ["pairs"], options={"pairs": {"max_pairs": 5}})
    assert [o.stage for o in outcomes] == ["pairs"] and outcomes[0].status == "done"
    assert len(pair_lists.read_pairs(scene.pairs_path)) == 5


def test_ingest_source_and_its_errors(tmp_path):
    result = d2p_data.ingest_source(
        REPO / "examples" / "orbit" / "orbit.mp4",
        tmp_path,
        name="api",
        options={"frames": {"fps": 0.5}},
        until="frames",
    )
    assert result.scene.root == tmp_path / "statues" / "api"
    assert [o.stage for o in result.outcomes] == ["frames"] and result.rejected is None
    with pytest.raises(InputError, match="max_mean_error"):
        d2p_data.ingest_source(
            REPO / "examples" / "orbit" / "orbit.mp4", tmp_path, name="api", options={"gate": {"max_mean_error": 2.0}}
        )
    with pytest.raises(InputError, match="not a scene folder"):
        d2p_data.open_scene(tmp_path)


def test_the_api_names_are_the_documented_ones():
    doc = (REPO / "docs" / "api.md").read_text(encoding="utf-8")
    for module in (d2p_data, d2p_eval):
        for name in module.__all__:
            assert getattr(module, name) is not None
            assert f"`{name}" in doc, name
    assert np.isclose(d2p_eval.pose_auc([0.0, 20.0], 10), 50.0)  # percent, as the paper reports


def test_the_example_in_docs_api_md_runs(tmp_path):
    """The page's example, as written, from a folder holding the repository's examples/."""
    import re
    import subprocess
    import sys

    code = re.search(r"```python\n(.*?)```", (REPO / "docs" / "api.md").read_text(encoding="utf-8"), re.S).group(1)
    (tmp_path / "examples").symlink_to(REPO / "examples")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert len(done.stdout.splitlines()) == 3 and (tmp_path / "runs" / "statues" / "orbit" / "dist").is_dir()
