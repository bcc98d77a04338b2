"""Image names no list can break: the frames stage's safe names, through ingest, export and d2p-eval."""

from __future__ import annotations

import json
import shutil

import pytest

from d2p_data.names import is_safe, safe_stem, safe_stems
from support.reference_export import reference_scenes


def test_safe_names_keep_safe_ones_and_fix_the_rest():
    assert safe_stems(["kermit000", "IMG_0001.v2"]) == ["kermit000", "IMG_0001.v2"]
    assert safe_stem("a photo, taken") == "a_photo_taken"
    assert safe_stem("Żółw café") == "Zow_cafe"
    assert safe_stem("-rf") == "_rf" and safe_stem(".hidden") == "_hidden" and safe_stem("日本") == "image"
    # made unique in order, never taking a name a safe source already has
    assert safe_stems(["a b", "a,b", "a_b"]) == ["a_b_2", "a_b_3", "a_b"]
    for name in ("a b", "a,b", "-x", "x\ty", "ä"):
        assert not is_safe(name)
    assert all(is_safe(n) for n in safe_stems(["a b", "a,b", "-x", "x\ty", "ä", "日本", "日本"]))


@pytest.mark.realdata
def test_awkward_names_go_through_ingest_export_and_the_evaluator(eval_cli, shared_data, tmp_path, cli):
    pytest.importorskip("poselib")
    from typer.testing import CliRunner

    from d2p_eval.cli import app as eval_app

    awkward = [
        "a photo, one",
        "-dash",
        "café 2",
        "x,y,z",
        "plain",
        "with space",
        "naïve",
        "--double",
        "comma,",
        "tab\there",
        "last",
    ]
    source = tmp_path / "photos"
    source.mkdir()
    originals = sorted((shared_data / "sfm" / "kermit").glob("*.jpg"))
    for name, path in zip(awkward, originals):
        shutil.copy(path, source / f"{name}.jpg")
    out = tmp_path / "runs"
    result = cli("ingest", source, "--out", out, "--no-anonymise", "--scene", "kermit")
    assert result.exit_code == 0, result.output
    scene = out / "statues" / "kermit"
    index = json.loads((scene / "frames.json").read_text())
    assert {r["source_name"] for r in index["kept"] + index["dropped_blurred"]} == {f"{n}.jpg" for n in awkward}
    published = sorted(p.name for p in (scene / "images").iterdir())
    assert published and all(is_safe(n) for n in published)
    assert "_dash.jpg" in published or "_dash.jpg" in {r["name"] for r in index["dropped_blurred"]}
    assert len(scene.joinpath("pairs.txt").read_text().split()) % 2 == 0
    exported = eval_cli("export", out, "--out", tmp_path / "ref")
    assert exported.exit_code == 0, exported.output
    scenes = reference_scenes(tmp_path / "ref")
    assert len(scenes[("statues", "kermit")]["pairs"]) == len(scene.joinpath("pairs.txt").read_text().splitlines())
    run = CliRunner().invoke(
        eval_app,
        [
            "run",
            "--dataset",
            str(tmp_path / "ref" / "data"),
            "--out",
            str(tmp_path / "eval"),
            "--no-gt",
            "--estimators",
            "B",
            "--iterations",
            "100",
            "--first",
            "6",
        ],
        env={"COLUMNS": "400"},
    )
    assert run.exit_code == 0, run.output
    rows = (tmp_path / "eval" / "pairs.csv").read_text().splitlines()
    assert len(rows) == 1 + 6
    # The reference's work folder holds the scene's GT file <scene>.h5 beside the matches files:
    # d2p-eval tells them apart by content, not by name.
    from d2p_eval.matches import find_matches_file, holds_matches

    work = tmp_path / "ref" / "work" / "statues"
    gt_file = work / "kermit" / "kermit.h5"
    assert not holds_matches(gt_file)
    shutil.copy(
        next((tmp_path / "eval" / "matches").glob("*/kermit_sift.h5")), work / "kermit" / "kermit_sift_8192_noresize.h5"
    )
    assert find_matches_file(work, "kermit").name == "kermit_sift_8192_noresize.h5"
    again = CliRunner().invoke(
        eval_app,
        [
            "run",
            "--dataset",
            str(tmp_path / "ref" / "data"),
            "--out",
            str(tmp_path / "eval2"),
            "--no-gt",
            "--estimators",
            "B",
            "--iterations",
            "100",
            "--first",
            "6",
            "--matches",
            str(work),
        ],
        env={"COLUMNS": "400"},
    )
    assert again.exit_code == 0, again.output

    def results(folder):
        import csv

        with open(folder / "pairs.csv", newline="") as fh:
            return [{k: v for k, v in row.items() if k != "runtime_s"} for row in csv.DictReader(fh)]

    assert results(tmp_path / "eval2") == results(tmp_path / "eval")  # the same matches, read back
