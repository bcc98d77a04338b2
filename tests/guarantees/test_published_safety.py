"""What a published package may carry, what export and report may touch, what the evaluator's
cache may reuse: issue 28 sections 1, 2 and 4, one test per class, on one built orbit scene."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

from d2p_data.io.package import manifest_text, write_tarball
from d2p_data.protocol import MANIFEST_FILE
from d2p_data.validate import validate_tarball


def _failed(report) -> dict:
    return {c.name: c.detail for c in report.checks if not c.passed}


def _members(tarball: Path) -> dict[str, bytes]:
    with tarfile.open(tarball) as tar:
        return {
            m.name.split("/", 1)[1]: tar.extractfile(m).read()
            for m in tar.getmembers()
            if m.isfile() and not m.name.endswith(MANIFEST_FILE)
        }


def _repack(tarball: Path, out: Path, edit, top: str = "orbit") -> Path:
    """The package with `edit(files)` applied and its manifest re-hashed: only the format
    checks can tell."""
    files = _members(tarball)
    edit(files)
    files[MANIFEST_FILE] = manifest_text(files).encode()
    write_tarball(out, top, files)
    return out


def _first_image(files: dict) -> str:
    return sorted(n for n in files if n.startswith("images/"))[0]


def _progressive_with(files: dict, segment: bytes) -> None:
    """The first image re-encoded as a progressive JPEG with `segment` between two scans."""
    from PIL import Image

    name = _first_image(files)
    buf = io.BytesIO()
    Image.open(io.BytesIO(files[name])).save(buf, "JPEG", progressive=True, quality=95)
    data = buf.getvalue()
    second_scan = data.find(b"\xff\xda", data.find(b"\xff\xda") + 2)
    files[name] = data[:second_scan] + segment + data[second_scan:]


def _as(fmt: str):
    def edit(files):
        from PIL import Image

        name = _first_image(files)
        buf = io.BytesIO()
        Image.open(io.BytesIO(files[name])).save(buf, fmt)
        files[name] = buf.getvalue()

    return edit


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    import zlib

    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


def _mask_with_text(files: dict) -> None:
    import cv2

    name = "masks/" + _first_image(files).split("/")[1].rsplit(".", 1)[0] + ".png"
    data = cv2.imencode(".png", np.full((8, 8), 255, np.uint8))[1].tobytes()
    files[name] = data[:33] + _png_chunk(b"tEXt", b"GPS\x0048.85,2.35") + data[33:]


@pytest.mark.parametrize(
    "edit, needle",
    [
        (_as("TIFF"), "a tiff file named .jpg"),
        (_as("WEBP"), "a webp file named .jpg"),
        (_as("PNG"), "a png file named .jpg"),
        (lambda f: _progressive_with(f, b"\xff\xe1\x00\x0eExif\x00\x00II*\x00\x08\x00"), "JPEG segment 0xE1"),
        (lambda f: _progressive_with(f, b"\xff\xfe\x00\x08secret"), "JPEG segment 0xFE"),
        (lambda f: _progressive_with(f, b"\xff\xe2\x00\x10ICC_PROFILE\x00\x01\x01"), "JPEG segment 0xE2"),
        (lambda f: f.update({_first_image(f): f[_first_image(f)] + b"lat=48.85"}), "bytes after the end"),
    ],
    ids=["tiff", "webp", "png", "exif-between-scans", "comment-between-scans", "icc", "trailing-bytes"],
)
def test_published_images_are_what_their_names_say_and_carry_nothing(orbit_scene, tmp_path, edit, needle):
    report = validate_tarball(_repack(orbit_scene.package_path, tmp_path / "p.tar.gz", edit))
    assert needle in _failed(report).get("image_metadata", ""), report.as_dict()


def test_a_mask_with_an_ancillary_chunk_fails(orbit_scene, tmp_path):
    report = validate_tarball(_repack(orbit_scene.package_path, tmp_path / "p.tar.gz", _mask_with_text))
    assert "PNG chunk tEXt" in _failed(report)["image_metadata"]


def _pairs_edit(change):
    def edit(files):
        record = json.loads(files["pairs.json"])
        pairs = files["pairs.txt"].decode().splitlines()
        change(record, pairs)
        files["pairs.json"] = json.dumps(record).encode()
        files["pairs.txt"] = ("\n".join(pairs) + "\n").encode()

    return edit


@pytest.mark.parametrize(
    "change, check, needle",
    [
        (lambda r, p: p.append(p[0]), "pairs_overlap", "listed twice"),
        (lambda r, p: p.append(" ".join(p[0].split()[::-1])), "pairs_overlap", "listed twice"),
        (lambda r, p: r["pairs"].pop(), "pairs_record", "other pairs than pairs.txt"),
        (
            lambda r, p: r["pairs"][0].update(covisible=r["pairs"][0]["covisible"] + 5),
            "pairs_record",
            "the model does not give",
        ),
        (lambda r, p: r.update(pairs="all"), "pairs_record", "pairs is not a list"),
        (lambda r, p: r.update(valid_pairs=-1), "pairs_record", "valid_pairs is not a count"),
    ],
    ids=["duplicate", "reversed-duplicate", "record-shorter", "record-count", "record-schema", "record-valid"],
)
def test_pairs_json_and_pairs_txt_are_checked_against_the_model(orbit_scene, tmp_path, change, check, needle):
    report = validate_tarball(_repack(orbit_scene.package_path, tmp_path / "p.tar.gz", _pairs_edit(change)))
    assert needle in _failed(report).get(check, ""), report.as_dict()


def _meta_edit(change):
    def edit(files):
        files["scene.json"] = change(json.loads(files["scene.json"]))

    return edit


def _set(**fields):
    return _meta_edit(lambda m: json.dumps({**m, **fields}).encode())


@pytest.mark.parametrize(
    "edit, needle",
    [
        (_meta_edit(lambda m: b"[]"), "not an object"),
        (_meta_edit(lambda m: b'{"name": "\xff"}'), "not UTF-8"),
        (_meta_edit(lambda m: b"[" * 50000 + b"]" * 50000), "nested too deeply"),
        (_set(gate=[1, 2]), "gate is not of type dict"),
        (_set(options="fast"), "options is not of type dict"),
        (_set(options={"pairs": 3}), "options.pairs is not a mapping"),
        (_set(anonymisation=[]), "anonymisation is not of type dict"),
        (_set(anonymisation={"applied": "yes"}), "anonymisation.applied is not of type bool"),
        (_set(schema=2), "schema 2 is not 1"),
        (_set(name="other"), "name 'other' is not the scene folder's"),
        (_set(category="/etc"), "category '/etc' is not a safe name"),
        (_set(gate={"cameras": "many"}), "gate.cameras is not a list"),
    ],
    ids=[
        "list",
        "utf8",
        "deep",
        "gate",
        "options",
        "options-stage",
        "anonymisation",
        "applied",
        "schema",
        "name",
        "category",
        "cameras",
    ],
)
def test_scene_json_of_any_other_shape_is_a_fail_line(orbit_scene, tmp_path, cli, edit, needle):
    package = _repack(orbit_scene.package_path, tmp_path / "p.tar.gz", edit)
    result = cli("validate", package)
    assert result.exit_code == 4, result.output
    assert "Traceback" not in result.output and "internal error" not in result.output
    assert needle in next(line for line in result.output.splitlines() if " scene_json " in line), result.output


def test_a_crafted_camera_fails_at_once(orbit_scene, tmp_path):
    def huge(meta):
        meta["gate"]["cameras"][0]["width"] = 10**9
        return json.dumps(meta).encode()

    start = time.perf_counter()
    report = validate_tarball(_repack(orbit_scene.package_path, tmp_path / "p.tar.gz", _meta_edit(huge)))
    assert time.perf_counter() - start < 60
    assert "is not two whole numbers" in _failed(report)["cameras_plausible"]

    def absurd(meta):
        meta["gate"]["cameras"][0]["params"][0] = 1e12
        return json.dumps(meta).encode()

    report = validate_tarball(_repack(orbit_scene.package_path, tmp_path / "q.tar.gz", _meta_edit(absurd)))
    assert "focal length outside" in _failed(report)["cameras_plausible"]


def _huge_png(width: int, height: int) -> bytes:
    """A valid PNG header declaring width x height, with a tiny (wrong) IDAT: decoding it would
    need gigabytes, its header says so in 40 bytes."""
    import zlib

    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 16))
        + _png_chunk(b"IEND", b"")
    )


def test_images_over_the_pixel_limit_fail_validate_and_ingest(orbit_scene, tmp_path, cli):
    def bomb(files):
        name = _first_image(files)
        del files[name]
        files[name.rsplit(".", 1)[0] + ".png"] = _huge_png(40000, 40000)

    report = validate_tarball(_repack(orbit_scene.package_path, tmp_path / "p.tar.gz", bomb))
    assert "pixel limit" in _failed(report)["images_decode"]
    import cv2

    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"p{i}.png"), np.full((32, 32, 3), 40 * i, np.uint8))
    (folder / "p2.png").write_bytes(_huge_png(40000, 40000))
    result = cli("ingest", folder, "--out", tmp_path / "runs", "--no-anonymise")
    assert result.exit_code == 2 and "p2.png" in result.output and "pixel limit" in result.output, result.output


def test_one_broken_scene_is_a_fail_row_and_the_others_are_checked(orbit_scene, tmp_path, cli):
    dataset = tmp_path / "ds"
    shutil.copytree(orbit_scene.root, dataset / "statues" / "good", ignore=shutil.ignore_patterns("dist"))
    meta = json.loads((dataset / "statues" / "good" / "scene.json").read_text())
    (dataset / "statues" / "good" / "scene.json").write_text(json.dumps({**meta, "name": "good"}))
    bad = dataset / "statues" / "bad"
    shutil.copytree(orbit_scene.root, bad, ignore=shutil.ignore_patterns("dist"))
    (bad / "scene.json").write_bytes(b"\xff\xfe")
    (bad / "sparse" / "cameras.bin").write_bytes(b"\xff" * 40)
    os.mkfifo(dataset / "statues" / "pipe.tar.gz")  # a FIFO found in a dataset is not opened
    result = cli("validate", dataset)
    assert result.exit_code == 4, result.output
    verdicts = {
        line.split()[-1]: line.split()[0] for line in result.output.splitlines() if line[:4] in ("PASS", "FAIL")
    }
    assert verdicts[str(dataset / "statues" / "good")] == "PASS" and verdicts[str(bad)] == "FAIL", result.output
    page = cli("report", dataset)
    assert page.exit_code == 0, page.output
    html = (dataset / "index.html").read_text()
    assert "unreadable" in html and "data-scene='statues/bad'" in html and "good" in html


def _dataset(orbit_scene, root: Path) -> Path:
    shutil.copytree(orbit_scene.root, root / "statues" / "orbit", ignore=shutil.ignore_patterns("dist"))
    return root


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--group", "/tmp/abs"], "invalid group name"),
        (["--group", "../../x"], "invalid group name"),
        (["--group", "."], "invalid group name"),
    ],
)
def test_export_writes_nothing_outside_out(eval_cli, orbit_scene, tmp_path, cli, args, needle):
    dataset = _dataset(orbit_scene, tmp_path / "ds")
    before = sorted(p for p in tmp_path.rglob("*"))
    result = eval_cli("export", dataset, "--out", tmp_path / "ref", *args)
    assert result.exit_code == 2 and needle in result.output, result.output
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_export_refuses_out_in_the_dataset_and_unsafe_categories(eval_cli, orbit_scene, tmp_path, cli):
    dataset = _dataset(orbit_scene, tmp_path / "ds")
    before = {p: p.stat().st_size for p in dataset.rglob("*") if p.is_file()}
    for out in (dataset, dataset / "statues", dataset / "statues" / "orbit" / "x"):
        result = eval_cli("export", dataset, "--out", out)
        assert result.exit_code == 2 and "overlap" in result.output, result.output
    assert {p: p.stat().st_size for p in dataset.rglob("*") if p.is_file()} == before
    meta_path = dataset / "statues" / "orbit" / "scene.json"
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "category": str(tmp_path / "victim")}))
    result = eval_cli("export", dataset, "--out", tmp_path / "ref")
    assert result.exit_code == 2 and "invalid category name" in result.output, result.output
    assert not (tmp_path / "victim").exists() and not (tmp_path / "ref").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("x")
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "category": "statues"}))
    result = eval_cli("export", dataset, "--out", mine)
    assert result.exit_code == 2 and "holds no export of d2p-data" in result.output, result.output


def test_export_groups_collisions_and_stale_derived_files(eval_cli, orbit_scene, tmp_path, cli):
    dataset = _dataset(orbit_scene, tmp_path / "ds")
    twin = dataset / "vegetation" / "orbit"  # the same name in another category
    shutil.copytree(dataset / "statues" / "orbit", twin)
    meta = json.loads((twin / "scene.json").read_text())
    (twin / "scene.json").write_text(json.dumps({**meta, "category": "vegetation"}))
    out = tmp_path / "ref"
    result = eval_cli("export", dataset, "--out", out, "--group", "all")
    assert result.exit_code == 2 and "two scenes named orbit" in result.output, result.output
    assert not out.exists()
    assert eval_cli("export", dataset, "--out", out).exit_code == 0
    work = out / "work" / "statues" / "orbit"
    (work / "orbit_sift.h5").write_bytes(b"old matches")
    (work / "full_results").mkdir()
    (work / "full_results" / "r.h5").write_bytes(b"old results")
    again = eval_cli("export", dataset / "statues" / "orbit", "--out", out)
    assert again.exit_code == 0 and (work / "orbit_sift.h5").is_file()  # unchanged scene: kept
    shutil.rmtree(twin)
    image = sorted((dataset / "statues" / "orbit" / "images").iterdir())[0]
    image.write_bytes(image.read_bytes()[:-2] + b"\x00\xff\xd9")  # a rebuilt scene's other bytes
    changed = eval_cli("export", dataset / "statues" / "orbit", "--out", out)
    assert changed.exit_code == 0 and "removed 2 derived files" in changed.output, changed.output
    assert not (work / "orbit_sift.h5").exists() and not (work / "full_results").exists()
    assert (work / "orbit.h5").is_file()


def test_export_writes_the_matches_d2p_eval_computed(eval_cli, orbit_scene, tmp_path, cli):
    from typer.testing import CliRunner

    from d2p_data.io.reference_layout import read_matches_h5
    from d2p_eval.cli import app as eval_app

    dataset = _dataset(orbit_scene, tmp_path / "ds")
    run = tmp_path / "res"
    result = CliRunner().invoke(
        eval_app,
        ["run", "--dataset", str(dataset), "--out", str(run), "--no-gt", "--estimators", "B", "--iterations", "20"],
    )
    assert result.exit_code == 0, result.output
    out = tmp_path / "ref"
    exported = eval_cli("export", dataset, "--out", out, "--matches", str(run), "--max-pairs", "5")
    assert exported.exit_code == 0, exported.output
    target = out / "work" / "statues" / "orbit" / "orbit_sift.h5"  # what eval_pose.py --matches sift opens
    pairs = [
        tuple(line.split(","))
        for line in (out / "work" / "statues" / "orbit" / "orbit_image_pairs.txt").read_text().splitlines()
    ]
    assert len(pairs) == 5
    from d2p_data.io.reference_layout import key_name

    assert len(read_matches_h5(target, [(key_name(a), key_name(b)) for a, b in pairs])) == 5
    config = json.loads((out / "d2p_benchmark.json").read_text())
    assert config["statues"]["subsets"]["orbit"]["max_pairs"] == 5
    bad = eval_cli("export", dataset, "--out", out, "--matches", "nosuch")
    assert bad.exit_code == 2 and "neither a matcher" in bad.output


def test_the_matches_cache_is_keyed_by_category_and_content(orbit_scene, tmp_path):
    import h5py
    from typer.testing import CliRunner

    from d2p_eval.cli import app as eval_app

    dataset = _dataset(orbit_scene, tmp_path / "ds")
    twin = dataset / "vegetation" / "orbit"
    shutil.copytree(dataset / "statues" / "orbit", twin)
    meta = json.loads((twin / "scene.json").read_text())
    (twin / "scene.json").write_text(json.dumps({**meta, "category": "vegetation"}))
    image = sorted((twin / "images").iterdir())[0]
    import cv2

    cv2.imwrite(str(image), cv2.flip(cv2.imread(str(image)), 1))  # other content, same name
    run = tmp_path / "res"
    result = CliRunner().invoke(
        eval_app,
        [
            "run",
            "--dataset",
            str(dataset),
            "--out",
            str(run),
            "--no-gt",
            "--estimators",
            "B",
            "--iterations",
            "20",
            "--first",
            "4",
        ],
    )
    assert result.exit_code == 0, result.output
    files = sorted(p.relative_to(run / "matches").as_posix() for p in (run / "matches").rglob("*.h5"))
    assert files == ["statues/orbit_sift.h5", "vegetation/orbit_sift.h5"]
    digests = []
    for name in files:
        with h5py.File(run / "matches" / name, "r") as fh:
            digests.append(str(fh["metadata"].attrs["content_sha256"]))
    assert digests[0] != digests[1]


def test_report_out_is_new_or_its_own(orbit_scene, tmp_path, cli):
    out = tmp_path / "rep"
    first = cli("report", orbit_scene.package_path, "--out", out)
    assert first.exit_code == 0 and (out / "index.html").is_file(), first.output
    again = cli("report", orbit_scene.package_path, "--out", out)  # its own folder: replaced
    assert again.exit_code == 0, again.output
    inside = cli("report", orbit_scene.package_path, "--out", orbit_scene.dist_dir)
    assert inside.exit_code == 2 and orbit_scene.package_path.is_file(), inside.output


def _start_killed(args: list[str], tmp: Path, marker: str) -> subprocess.Popen:
    env = {**os.environ, "TMPDIR": str(tmp)}
    proc = subprocess.Popen(
        [sys.executable, "-c", "from d2p_data.cli.entry import main; main()", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp.glob(f"{marker}*")) and proc.poll() is None:
        time.sleep(0.002)
    return proc


def test_sigterm_removes_temp_folders_and_dead_ones_are_cleared(orbit_scene, tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = _start_killed(["validate", str(orbit_scene.package_path)], tmp, "d2p-validate-")
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "Traceback" not in err, err
    assert list(tmp.iterdir()) == []
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp / f"d2p-validate-{dead.pid}-abcd"  # left by a process killed with SIGKILL
    stale.mkdir()
    (stale / "x").write_bytes(b"1")
    subprocess.run(
        [
            sys.executable,
            "-c",
            "from d2p_data.cli.entry import main; main()",
            "validate",
            str(orbit_scene.package_path),
        ],
        env={**os.environ, "TMPDIR": str(tmp)},
        capture_output=True,
        timeout=300,
    )
    assert not stale.exists()


def test_ctrl_c_while_loading_prints_no_traceback(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-c", "from d2p_data.cli.entry import main; main()", "status", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.15)  # inside the imports of the command line
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert "Traceback" not in err, err


def test_export_checks_its_inputs_first_and_leaves_no_half_copy(eval_cli, orbit_scene, tmp_path, cli, monkeypatch):
    """Issue 39: a FIFO among the images is refused before anything is copied (exit 2, one line
    naming it); a failure during the copy removes what that run made, so the rerun works."""
    dataset = _dataset(orbit_scene, tmp_path / "ds")
    image = sorted((dataset / "statues" / "orbit" / "images").iterdir())[5]
    kept = image.read_bytes()
    image.unlink()
    os.mkfifo(image)
    out = tmp_path / "ref"
    result = eval_cli("export", dataset, "--out", out)
    assert result.exit_code == 2 and str(image) in result.output and "not a regular file" in result.output, (
        result.output
    )
    assert len(result.output.strip().splitlines()) == 1 and not out.exists()
    image.unlink()
    image.write_bytes(kept)
    from d2p_eval import reference_export

    real = reference_export.export_scene

    def fails_after_copying(scene, data_dir, work_dir, pairs):
        real(scene, data_dir, work_dir, pairs)
        raise OSError(28, "No space left on device")

    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setattr(reference_export, "export_scene", fails_after_copying)
    for target in (out, empty):
        with pytest.raises(OSError):
            reference_export.export_reference(dataset, target)
    assert not out.exists() and list(empty.iterdir()) == []
    monkeypatch.setattr(reference_export, "export_scene", real)
    result = eval_cli("export", dataset, "--out", out)
    assert result.exit_code == 0 and (out / ".d2p-export.json").is_file(), result.output
