"""scene.json has one writer (d2p_data/scene_record.py): stages return their records, the
runner composes them. Rerunning one stage of a built scene, alone, leaves scene.json and the
package as they were; a re-ingest keeps every record; a forgotten stage's record goes."""

from __future__ import annotations

import ast
import json
import shutil

import pytest

import d2p_data
from d2p_data import scene_record
from d2p_data.ingest import ingest
from d2p_data.stages import STAGE_NAMES, STAGES
from d2p_data.state import SceneState
from support import ORBIT, REPO


def _copy(orbit_scene, tmp_path) -> d2p_data.SceneDir:
    copy = tmp_path / "statues" / "orbit"
    shutil.copytree(orbit_scene.root, copy)
    return d2p_data.open_scene(copy)


def _snapshot(scene) -> tuple[bytes, bytes]:
    return scene.scene_json_path.read_bytes(), scene.package_path.read_bytes()


@pytest.mark.parametrize("stage", STAGE_NAMES)
def test_rerunning_one_stage_alone_leaves_scene_json_and_the_package_unchanged(orbit_scene, tmp_path, stage):
    scene = _copy(orbit_scene, tmp_path)
    before = _snapshot(scene)
    outcomes = d2p_data.run_stages(scene, [stage], force=True)
    assert [(o.stage, o.status) for o in outcomes] == [(stage, "done")]
    assert _snapshot(scene) == before
    # what ran after it still holds: the next full run skips every stage
    again = d2p_data.run_stages(scene)
    assert {o.status for o in again} == {"skipped"}, [(o.stage, o.status) for o in again]


def test_a_reingest_keeps_every_record(orbit_scene, tmp_path):
    scene = _copy(orbit_scene, tmp_path)
    meta = scene.read_meta()
    for section in ("stats", "gate", "cameras", "anonymisation"):
        assert section in meta, section
    spec = ORBIT
    for _ in range(2):  # the second re-ingest of the issue lost the anonymisation record
        result = ingest(spec, tmp_path, overrides={"frames": {"fps": 0.5}})
        assert {o.status for o in result.outcomes} == {"skipped"}
        assert scene.read_meta() == meta


def test_a_forgotten_stage_takes_its_record_with_it(orbit_scene, tmp_path):
    scene = _copy(orbit_scene, tmp_path)
    state = SceneState.load(scene)
    state.drop(["gate", "undistort", "anonymise", "pairs", "package"])
    meta = scene_record.write(scene, state)
    assert set(meta["stats"]) == {"frames", "sfm"}
    assert not {"gate", "cameras", "anonymisation"} & set(meta)
    assert meta["name"] == "orbit" and meta["options"] == json.loads(scene.scene_json_path.read_text())["options"]


def test_an_entry_from_before_stage_records_keeps_its_section(orbit_scene, tmp_path):
    scene = _copy(orbit_scene, tmp_path)
    meta = scene.read_meta()
    state = SceneState.load(scene)
    for name in ("gate", "undistort", "anonymise"):  # as a state.json written by an earlier version
        entry = state.get(name)
        entry.pop("record")
        state.set(name, entry)
    assert scene_record.write(scene, state) == meta


def test_scene_json_has_one_writer_and_each_section_one_owner():
    owners = [s for stage in STAGES for s in stage.record_sections]
    assert len(owners) == len(set(owners)) and "stats" not in owners
    writers = []
    for path in sorted((REPO / "d2p_data").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if (
                isinstance(node, ast.Attribute)
                and node.attr in ("write_meta", "update_meta")
                and isinstance(node.ctx, ast.Load)
            ):
                writers.append(path.relative_to(REPO).as_posix())
    assert sorted(set(writers)) == ["d2p_data/scene_record.py"]
