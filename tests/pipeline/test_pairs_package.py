"""pairs (against a brute-force rule), packaging determinism, validate on every kind of damage,
build past a failing scene, and the export for the reference evaluator."""

from __future__ import annotations

import io
import itertools
import json
import shutil
import tarfile
from pathlib import Path, PureWindowsPath

import numpy as np
import pytest

from d2p_data.ingest import options_from_meta
from d2p_data.io import colmap
from d2p_data.io.colmap import observations
from d2p_data.io.hashing import sha256_file
from d2p_data.protocol import covisibility, sample_pairs
from d2p_data.runner import run_stages
from d2p_data.scene import SceneDir
from d2p_data.validate import validate_path, validate_tarball
from support import REPO
from support.reference_export import reference_scenes


def brute_force_pairs(recon, min_covisible=20, min_overlap=0.1):
    """The reference rule written out plainly: dicts, sets, one pair at a time."""
    images = [recon.image(i) for i in sorted(recon.reg_image_ids())]
    pts = [{p.point3D_id: p.xy for p in im.points2D if p.has_point3D()} for im in images]
    out = {}
    for a, b in itertools.combinations(range(len(images)), 2):
        common = set(pts[a]) & set(pts[b])
        if len(common) < 2:
            out[(a, b)] = (len(common), 0.0)
            continue
        areas = []
        for k in (a, b):
            xy = np.array([pts[k][p] for p in common])
            w, h = images[k].camera.width, images[k].camera.height
            areas.append((xy[:, 0].max() - xy[:, 0].min()) * (xy[:, 1].max() - xy[:, 1].min()) / (w * h))
        out[(a, b)] = (len(common), min(areas))
    return out


def synthetic_model(num_frames=40, num_points=600, seed=3):
    import pycolmap

    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1,
        num_cameras_per_rig=1,
        num_frames_per_rig=num_frames,
        num_points3D=num_points,
        camera_width=640,
        camera_height=480,
    )
    pycolmap.set_random_seed(seed)
    recon = pycolmap.synthesize_dataset(options)
    rng = np.random.default_rng(seed)
    # Drop observations at random so that co-visibility and overlap vary between pairs.
    for image_id in recon.reg_image_ids():
        image = recon.image(image_id)
        for k, p in enumerate(image.points2D):
            if p.has_point3D() and rng.random() < 0.5:
                recon.delete_observation(image_id, k)
    return recon


def test_covisibility_matches_brute_force():
    recon = synthetic_model()
    i, j, count, overlap = covisibility(observations(recon))
    expected = brute_force_pairs(recon)
    got = {(int(a), int(b)): (int(c), float(o)) for a, b, c, o in zip(i, j, count, overlap)}
    for pair, (c, o) in expected.items():
        gc, go = got.get(pair, (0, 0.0))
        assert gc == c, pair
        assert go == pytest.approx(o, abs=1e-9), pair
    valid = [p for p, (c, o) in expected.items() if c >= 20 and o >= 0.1]
    invalid = [p for p, (c, o) in expected.items() if not (c >= 20 and o >= 0.1)]
    assert valid and invalid  # the fixture exercises both sides of the rule


def test_sampling_is_deterministic_and_balanced():
    rng = np.random.default_rng(0)
    i = rng.integers(0, 30, 2000)
    j = (i + rng.integers(1, 30, 2000)) % 30
    i, j = np.minimum(i, j), np.maximum(i, j)
    first = sample_pairs(i, j, 30, 250, seed=100)
    assert np.array_equal(first, sample_pairs(i, j, 30, 250, seed=100))
    assert len(first) == 250 == len(set(first.tolist()))
    assert not np.array_equal(first, sample_pairs(i, j, 30, 250, seed=101))
    # The reference draws with np.random.seed(seed); np.random.choice(..., p=w, replace=False).
    freq = np.bincount(i, minlength=30) + np.bincount(j, minlength=30)
    w = 1.0 / (freq[i] + freq[j])
    np.random.seed(100)
    reference = np.random.choice(len(i), size=250, replace=False, p=w / w.sum())
    assert np.array_equal(first, reference)  # in the order drawn: the reference's --first N
    assert np.array_equal(sample_pairs(i[:10], j[:10], 30, 250, seed=100), np.arange(10))


def test_pairs_recorded_with_overlap(orbit_scene):
    data = json.loads(orbit_scene.pairs_json_path.read_text())
    assert data["pairs"] and all(p["overlap"] >= 0.1 and p["covisible"] >= 20 for p in data["pairs"])
    lines = orbit_scene.pairs_path.read_text().splitlines()
    assert len(lines) == len(data["pairs"])


def test_package_is_byte_identical_and_valid(orbit_scene, tmp_path):
    first = sha256_file(orbit_scene.package_path)
    copy = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_scene.root, copy.root)
    pairs_before = copy.pairs_path.read_text()
    outcomes = run_stages(copy, options_from_meta(copy), select=["pairs", "package"], force=True)
    assert [o.status for o in outcomes] == ["done", "done"]
    assert copy.pairs_path.read_text() == pairs_before  # the same model and seed give the same pairs
    assert sha256_file(copy.package_path) == first
    with tarfile.open(orbit_scene.package_path) as tar:
        members = tar.getmembers()
    assert all(m.mtime == 0 and m.uid == 0 and m.uname == "" for m in members)
    assert [m.name for m in members] == sorted(m.name for m in members)
    reports = validate_path(orbit_scene.root)
    assert [r.kind for r in reports] == ["scene folder", "tarball"] and all(r.passed for r in reports)


def _rewrite(tarball: Path, out: Path, edit) -> Path:
    """Copy a tarball member by member, letting `edit(info, data)` change, drop or add members."""
    with tarfile.open(tarball) as src, tarfile.open(out, "w:gz") as dst:
        for info in src.getmembers():
            data = src.extractfile(info).read() if info.isfile() else None
            for new_info, new_data in edit(info, data):
                dst.addfile(new_info, io.BytesIO(new_data) if new_data is not None else None)
    return out


def _failed(report) -> dict:
    return {c.name: c.detail for c in report.checks if not c.passed}


def _keep(info, data):
    yield info, data


def test_validate_catches_a_flipped_byte(orbit_scene, tmp_path):
    def flip(info, data):
        if info.name.endswith("frame_00002.jpg"):
            data = data[:1000] + bytes([data[1000] ^ 1]) + data[1001:]
        yield info, data

    failed = _failed(validate_tarball(_rewrite(orbit_scene.package_path, tmp_path / "t.tar.gz", flip)))
    assert "manifest" in failed and "frame_00002.jpg" in failed["manifest"]


def test_validate_catches_missing_and_extra_files(orbit_scene, tmp_path):
    def drop(info, data):
        if not info.name.endswith("pairs.json"):
            yield info, data

    failed = _failed(validate_tarball(_rewrite(orbit_scene.package_path, tmp_path / "m.tar.gz", drop)))
    assert "missing ['pairs.json']" in failed["manifest"]

    def add(info, data):
        yield info, data
        if info.name.endswith("scene.json"):
            extra = tarfile.TarInfo(info.name.replace("scene.json", "notes.txt"))
            extra.size = 5
            yield extra, b"hello"

    failed = _failed(validate_tarball(_rewrite(orbit_scene.package_path, tmp_path / "e.tar.gz", add)))
    # an unlisted member is refused unwritten, so it can never pass as part of the scene
    assert "member not listed in MANIFEST.sha256 refused: orbit/notes.txt" in failed["tar_members"]


def test_validate_refuses_dotdot_and_links_and_writes_nothing_outside(orbit_scene, tmp_path):
    outside = tmp_path / "escaped.txt"

    def dotdot(info, data):
        yield info, data
        if info.name.endswith("scene.json"):
            evil = tarfile.TarInfo("orbit/../../escaped.txt")
            evil.size = 4
            yield evil, b"evil"

    report = validate_tarball(_rewrite(orbit_scene.package_path, tmp_path / "d.tar.gz", dotdot))
    assert "'..' refused" in _failed(report)["tar_members"]
    assert not outside.exists()

    def link(info, data):
        yield info, data
        if info.name.endswith("scene.json"):
            sym = tarfile.TarInfo("orbit/images/link.jpg")
            sym.type = tarfile.SYMTYPE
            sym.linkname = "/etc/passwd"
            yield sym, None

    report = validate_tarball(_rewrite(orbit_scene.package_path, tmp_path / "l.tar.gz", link))
    assert "link member refused" in _failed(report)["tar_members"]

    def absolute(info, data):
        yield info, data
        if info.name.endswith("scene.json"):
            evil = tarfile.TarInfo(str(outside))
            evil.size = 4
            yield evil, b"evil"

    report = validate_tarball(_rewrite(orbit_scene.package_path, tmp_path / "a.tar.gz", absolute))
    assert "absolute member path refused" in _failed(report)["tar_members"]
    assert not outside.exists()


def test_unpack_refuses_oversized_members_and_special_files(tmp_path):
    from d2p_data.io.package import safe_unpack

    tarball = tmp_path / "odd.tar.gz"
    with tarfile.open(tarball, "w:gz") as tar:
        listing = ("0" * 64 + "  ok.txt\n" + "0" * 64 + "  images/big.jpg\n").encode()
        manifest = tarfile.TarInfo("scene/MANIFEST.sha256")
        manifest.size = len(listing)
        tar.addfile(manifest, io.BytesIO(listing))
        fifo = tarfile.TarInfo("scene/fifo")
        fifo.type = tarfile.FIFOTYPE
        tar.addfile(fifo)
        small = tarfile.TarInfo("scene/ok.txt")
        small.size = 2
        tar.addfile(small, io.BytesIO(b"ok"))
        big = tarfile.TarInfo("scene/images/big.jpg")
        big.size = 4096
        tar.addfile(big, io.BytesIO(bytes(4096)))
    dest = tmp_path / "out"
    dest.mkdir()
    report = safe_unpack(tarball, dest, max_member=1024)
    assert any("member refused: scene/images/big.jpg (4096 bytes)" in p for p in report.problems)
    assert any("special member" in p for p in report.problems)
    assert sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file()) == [
        "scene/MANIFEST.sha256",
        "scene/ok.txt",
    ]


def _damaged_scene(orbit_scene, tmp_path, damage) -> SceneDir:
    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_scene.root, scene.root)
    damage(scene)
    return scene


def test_validate_rejects_high_reprojection_error(orbit_scene, tmp_path):
    def shift(scene):
        recon = colmap.read_model(scene.sparse_dir)
        for image_id in recon.reg_image_ids():
            image = recon.image(image_id)
            for k in range(len(image.points2D)):
                image.points2D[k].xy = image.points2D[k].xy + np.array([1.5, 0.5])
        colmap.write_model(recon, scene.sparse_dir)

    scene = _damaged_scene(orbit_scene, tmp_path, shift)
    failed = _failed(validate_path(scene.root)[0])
    assert "reprojection_error" in failed and "must be < 1 px" in failed["reprojection_error"]


def test_validate_rejects_a_non_pinhole_camera(orbit_scene, tmp_path, cli):
    import pycolmap

    def distort(scene):
        recon = colmap.read_model(scene.sparse_dir)
        camera = recon.cameras[1]
        fx, fy, cx, cy = camera.params
        recon.cameras[1] = pycolmap.Camera(
            model="SIMPLE_RADIAL", width=camera.width, height=camera.height, params=[fx, cx, cy, 0.0], camera_id=1
        )
        colmap.write_model(recon, scene.sparse_dir)

    scene = _damaged_scene(orbit_scene, tmp_path, distort)
    failed = _failed(validate_path(scene.root)[0])
    assert "cameras_pinhole" in failed and "not PINHOLE" in failed["cameras_pinhole"]
    result = cli("validate", scene.root)
    assert result.exit_code == 4 and "FAIL cameras_pinhole" in result.output
    as_json = json.loads(cli("validate", orbit_scene.root, "--json").output)
    assert as_json["passed"] is True and len(as_json["scenes"]) == 2


def test_packaging_refuses_a_scene_that_is_not_anonymised(orbit_scene, tmp_path):
    def ask_for_anonymisation(scene):
        meta = scene.read_meta()
        meta["anonymise"] = True
        scene.write_meta(meta)
        scene.package_path.unlink()

    scene = _damaged_scene(orbit_scene, tmp_path, ask_for_anonymisation)
    outcome = run_stages(scene, options_from_meta(scene), select=["package"], force=True)[0]
    assert outcome.status == "rejected" and "not anonymised" in outcome.reason
    assert not scene.package_path.exists()
    assert "anonymisation" in _failed(validate_path(scene.root)[0])


def test_build_keeps_going_past_a_failing_scene(tmp_path, cli):
    from support.helpers import textured, write_av_video

    write_av_video(tmp_path / "flat.mp4", [textured(96, 128, 0)] * 60, fps=10)  # no motion at all
    shutil.copy(REPO / "examples" / "orbit" / "orbit.mp4", tmp_path / "orbit.mp4")
    (tmp_path / "scene_manifest.yaml").write_text(
        "version: 1\nscenes:\n"
        "  - {name: orbit, category: statues, source: orbit.mp4, anonymise: false,\n"
        "     options: {frames: {fps: 0.5}}}\n"
        "  - {name: flat, category: statues, source: flat.mp4, anonymise: false}\n"
    )
    result = cli("build", tmp_path / "scene_manifest.yaml", "--out", tmp_path / "runs", "--jobs", 2)
    assert result.exit_code == 4, result.output
    rows = {line.split()[0]: line for line in result.output.splitlines() if line.startswith(("orbit", "flat"))}
    assert " done " in rows["orbit"] and (" rejected " in rows["flat"] or " failed " in rows["flat"])
    assert "1/2 scenes done" in result.output
    # issue 40: the parallel path says when each scene starts, as the serial one does
    assert "build: statues/orbit started (1 of 2)" in result.output, result.output
    assert "build: statues/flat started (2 of 2)" in result.output
    assert (tmp_path / "runs" / "statues" / "orbit" / "dist" / "orbit.tar.gz").is_file()


def _read_images_bin(path: Path) -> dict:
    """cameras/images .bin as the reference's own (pre-rig) reader parses images.bin."""
    import struct

    out = {}
    with open(path, "rb") as fh:
        (count,) = struct.unpack("<Q", fh.read(8))
        for _ in range(count):
            image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = struct.unpack("<I7dI", fh.read(64))
            name = b""
            while (c := fh.read(1)) != b"\0":
                name += c
            (num_points,) = struct.unpack("<Q", fh.read(8))
            fh.read(24 * num_points)
            out[name.decode()] = (np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), camera_id)
    return out


def test_export_is_read_by_the_reference_data_path(eval_cli, orbit_scene, tmp_path, cli):
    dataset = tmp_path / "ds"
    shutil.copytree(orbit_scene.root, dataset / "statues" / "orbit")
    second = dataset / "vegetation" / "orbit_v"
    shutil.copytree(orbit_scene.root, second)
    meta = json.loads((second / "scene.json").read_text())
    (second / "scene.json").write_text(json.dumps({**meta, "name": "orbit_v", "category": "vegetation"}))
    out = tmp_path / "ref"
    result = eval_cli("export", dataset, "--out", out)
    assert result.exit_code == 0, result.output
    config = json.loads((out / "d2p_benchmark.json").read_text())
    assert sorted(config) == ["statues", "vegetation"]  # one group per category, in one file
    assert config["statues"]["path"] == "data/statues" and config["statues"]["work_path"] == "work/statues"
    # The work folder is <work_path>/<scene>/ (the reference's layout), never flat.
    assert not list((out / "work" / "statues").glob("*.h5"))
    moved = tmp_path / "moved"
    shutil.move(str(out), moved)  # relative paths: an export can be moved or shared
    scenes = reference_scenes(moved)
    assert set(scenes) == {("statues", "orbit"), ("vegetation", "orbit_v")}
    orbit = scenes[("statues", "orbit")]
    ours = [tuple(line.split()) for line in (orbit_scene.pairs_path).read_text().splitlines()]
    assert orbit["pairs"] == [(rf"images\{a}", rf"images\{b}") for a, b in ours]  # same pairs, same order
    # the list written is the one evaluated: the reference takes it whole, never draws again
    assert orbit["max_pairs"] == len(orbit["pairs"])
    images = _read_images_bin(orbit["data"] / "sparse" / "images.bin")
    for key, gt in orbit["gt"].items():
        name = PureWindowsPath(key).name
        qw, qx, qy, qz = images[name][0]
        R_bin = np.array(
            [
                [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
            ]
        )
        assert np.allclose(gt["R"], R_bin, atol=1e-9) and np.allclose(gt["T"], images[name][1])
        import cv2

        height, width = cv2.imread(str(orbit["data"] / "images" / name)).shape[:2]
        assert gt["K"][2, 2] == 1 and gt["K"][0, 0] > 0 and list(gt["size"]) == [width, height]
    # A second export with another group merges into the same JSON instead of replacing it, and
    # the scene moves there (a scene lives in one group: it is evaluated once); its list is
    # drawn down to 7 as d2p-eval --max-pairs 7 draws it.
    from d2p_data.protocol import redraw

    again = eval_cli("export", dataset / "statues" / "orbit", "--out", moved, "--group", "extra", "--max-pairs", "7")
    assert again.exit_code == 0, again.output
    merged = reference_scenes(moved)
    assert set(merged) == {("vegetation", "orbit_v"), ("extra", "orbit")}
    assert "statues/orbit: moved to extra/orbit" in again.output and not (moved / "data" / "statues").exists()
    assert merged[("extra", "orbit")]["max_pairs"] == 7
    assert merged[("extra", "orbit")]["pairs"] == [(rf"images\{a}", rf"images\{b}") for a, b in redraw(ours, 7)]


def test_a_longer_fixed_list_is_drawn_as_the_reference_draws(orbit_scene):
    from d2p_data.protocol import redraw

    pairs = [tuple(line.split()) for line in orbit_scene.pairs_path.read_text().splitlines()]
    assert redraw(pairs, 0) == pairs and redraw(pairs, len(pairs)) == pairs
    drawn = redraw(pairs, 7)
    assert len(drawn) == 7 == len(set(drawn)) and set(drawn) <= set(pairs)
    assert drawn == redraw(pairs, 7)  # seed 100, as the reference
    # The reference: np.random.seed(100); np.random.choice(len, size, replace=False, p=1/(freq_i+freq_j))
    freq = {}
    for a, b in pairs:
        freq[a] = freq.get(a, 0) + 1
        freq[b] = freq.get(b, 0) + 1
    w = np.array([1.0 / (freq[a] + freq[b]) for a, b in pairs])
    np.random.seed(100)
    assert drawn == [pairs[k] for k in np.random.choice(len(pairs), size=7, replace=False, p=w / w.sum())]


def test_d2p_data_export_names_the_command_that_took_it_over(cli, tmp_path):
    """The export moved to d2p-eval (it writes d2p-eval's matches): the old command says so in
    one line and writes nothing."""
    result = cli("export", tmp_path / "runs", "--out", tmp_path / "reference")
    assert result.exit_code == 2 and "d2p-eval export" in result.output
    assert len(result.output.strip().splitlines()) <= 2 and not (tmp_path / "reference").exists()
