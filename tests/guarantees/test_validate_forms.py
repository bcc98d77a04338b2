"""validate proves what is on disk whatever form it arrived in (issue 37): an unpacked package is
held to its manifest, a stale package is found, a tarball is one intact gzip stream of one tar,
both stored copies of the poses are checked, tar headers and member counts are bounded before
they are read, and every FAIL names its cause in words. One test per class, through the CLI."""

from __future__ import annotations

import bz2
import gzip
import json
import lzma
import shutil
import struct
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest
from test_validate_hardening import _repack  # a package re-hashed after an edit

from d2p_data.scene import SceneDir
from support import REPO

EXCEPTION_NAMES = ("Error:", "Error(", "Exception", "Traceback", "internal error", "unordered_map")


def _lines(result) -> dict[str, str]:
    """check name -> its line, for the FAIL lines of a validate run."""
    out = {}
    for line in result.output.splitlines():
        parts = line.split()
        if len(parts) > 2 and parts[0] == "FAIL" and not parts[1].endswith(":"):
            out[parts[1]] = line
    return out


def _clean(result) -> None:
    assert not any(word in result.output for word in EXCEPTION_NAMES), result.output


# --- 1. the form is told from what is there -------------------------------------------------


def test_an_unpacked_package_is_held_to_its_manifest(orbit_scene, tmp_path, cli):
    with tarfile.open(orbit_scene.package_path) as tar:
        tar.extractall(tmp_path, filter="data")
    folder = tmp_path / "orbit"
    image = sorted((folder / "images").iterdir())[0]
    data = bytearray(image.read_bytes())
    data[len(data) // 2] ^= 0xFF  # still decodes: only the manifest can see it
    image.write_bytes(bytes(data))
    result = cli("validate", folder)
    assert result.exit_code == 4, result.output
    assert result.output.startswith(f"FAIL  unpacked package: {folder}"), result.output
    assert f"changed ['images/{image.name}']" in _lines(result)["manifest"]
    _clean(result)


def test_a_folder_whose_form_cannot_be_told_fails(orbit_scene, tmp_path, cli):
    folder = tmp_path / "orbit"
    shutil.copytree(orbit_scene.root, folder, ignore=shutil.ignore_patterns("state.json", "dist"))
    result = cli("validate", folder)
    assert result.exit_code == 4, result.output
    assert result.output.startswith(f"FAIL  unknown folder: {folder}") and "cannot be told" in _lines(result)["form"]
    assert len(result.output.strip().splitlines()) == 2  # no check ran on a guess


def test_a_dataset_of_every_form(orbit_scene, tmp_path, cli):
    root = tmp_path / "mixed"
    shutil.copytree(orbit_scene.root, root / "statues" / "orbit")
    with tarfile.open(orbit_scene.package_path) as tar:
        tar.extractall(root / "unpacked", filter="data")
    shutil.copy(orbit_scene.package_path, root / "copy.tar.gz")
    shutil.copytree(orbit_scene.published.sparse_dir, root / "stray" / "sparse")
    result = cli("validate", root)
    assert result.exit_code == 4, result.output
    heads = sorted(line for line in result.output.splitlines() if line.startswith(("PASS", "FAIL")))
    assert heads == sorted(
        [
            f"PASS  scene folder: {root / 'statues' / 'orbit'}",
            f"PASS  tarball: {root / 'statues' / 'orbit' / 'dist' / 'orbit.tar.gz'}",
            f"PASS  unpacked package: {root / 'unpacked' / 'orbit'}",
            f"PASS  tarball: {root / 'copy.tar.gz'}",
            f"FAIL  unknown folder: {root / 'stray'}",
        ]
    ), result.output


# --- 2. a stale package, and status from one source -----------------------------------------


def test_a_stale_package_fails_and_status_agrees(orbit_scene, tmp_path, cli):
    scene = SceneDir(tmp_path / "statues" / "orbit")
    shutil.copytree(orbit_scene.root, scene.root)
    valid = json.loads(scene.pairs_json_path.read_text())["valid_pairs"]
    assert cli("pairs", scene.root, "--max-pairs", str(valid // 2)).exit_code == 0  # fewer pairs than published
    result = cli("validate", scene.root)
    assert result.exit_code == 4, result.output
    line = _lines(result)["package_current"]
    assert "package out of date (pairs.json, pairs.txt, scene.json differ): run d2p-data package" in line, line
    assert f"PASS  tarball: {scene.package_path}" in result.output  # intact, only out of date
    text = cli("status", scene.root).output

    document = json.loads(cli("status", scene.root, "--json").output)
    shown = {row["stage"]: row["status"] for row in document["stages"]}
    assert shown["package"] == "not run" and "package    not run" in text, (shown, text)
    for stage, status in shown.items():
        assert f"  {stage:<10} {status}" in text
    assert cli("package", scene.root).exit_code == 0
    assert cli("validate", scene.root).exit_code == 0


# --- 3. one gzip stream of one tar ------------------------------------------------------------


def _gunzipped(orbit_scene) -> bytes:
    return gzip.decompress(orbit_scene.package_path.read_bytes())


@pytest.mark.parametrize(
    "case, reason",
    [
        ("cut 8", "truncated: the gzip stream is cut short"),
        ("cut 20", "truncated: the gzip stream is cut short"),
        ("garbage", "1000 bytes after the end of the gzip stream"),
        ("twice", "bytes after the end of the gzip stream"),
        ("two tars", "data after the tar's end-of-archive blocks"),
        ("crc", "the gzip CRC-32 does not match"),
        ("xz", "the file is xz-compressed, not gzip"),
        ("bz2", "the file is bzip2-compressed, not gzip"),
        ("plain", "the file is an uncompressed tar, not gzip"),
        ("cut member", "truncated member orbit/"),
    ],
)
def test_a_tarball_that_is_not_intact_fails(orbit_scene, tmp_path, cli, case, reason):
    package = orbit_scene.package_path.read_bytes()

    def crc() -> bytes:
        flipped = bytearray(package)
        flipped[-8] ^= 1
        return bytes(flipped)

    make = {
        "cut 8": lambda: package[:-8],
        "cut 20": lambda: package[:-20],
        "garbage": lambda: package + bytes(range(250)) * 4,
        "twice": lambda: package + package,
        "two tars": lambda: gzip.compress(_gunzipped(orbit_scene) * 2, mtime=0),
        "crc": crc,
        "xz": lambda: lzma.compress(_gunzipped(orbit_scene)),
        "bz2": lambda: bz2.compress(_gunzipped(orbit_scene)),
        "plain": lambda: _gunzipped(orbit_scene),
        "cut member": lambda: gzip.compress(_gunzipped(orbit_scene)[:-20000], mtime=0),
    }
    made = make[case]()  # only this case's file is made
    path = tmp_path / "orbit.tar.gz"
    path.write_bytes(made)
    result = cli("validate", path)
    assert result.exit_code == 4, result.output
    assert reason in _lines(result)["stream"], result.output
    assert "tar_members" not in result.output  # nothing was unpacked
    _clean(result)


# --- 4. two copies of the poses -------------------------------------------------------------


def _edit_images_bin(data: bytes, change) -> bytes:
    """change(k, q, t) -> (q, t) for the k-th image record of images.bin."""
    out = bytearray(data)
    (n,) = struct.unpack_from("<Q", out, 0)
    pos = 8
    for k in range(n):
        pose = np.array(struct.unpack_from("<7d", out, pos + 4))
        q, t = change(k, pose[:4], pose[4:])
        struct.pack_into("<7d", out, pos + 4, *q, *t)
        pos = out.index(b"\0", pos + 64) + 1
        (m,) = struct.unpack_from("<Q", out, pos)
        pos += 8 + 24 * m
    return bytes(out)


def _rotated(q):
    w, x, y, z = q  # a quarter turn about z, composed
    c = s = np.sqrt(0.5)
    return np.array([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w])


@pytest.mark.parametrize(
    "case, change, reason",
    [
        ("moved", lambda k, q, t: (_rotated(q), t + [3.0, -2.0, 5.0]), "images.bin and frames.bin give poses 90 deg"),
        (
            "nan",
            lambda k, q, t: (q, t * np.nan if k == 2 else t),
            "the pose of image 3 (frame_00002.jpg) is not finite",
        ),
        (
            "inf",
            lambda k, q, t: ((q * np.inf if k == 0 else q), t),
            "the pose of image 1 (frame_00000.jpg) is not finite",
        ),
        ("zero", lambda k, q, t: (q * 0 if k == 1 else q, t), "has a rotation quaternion of norm 0, not 1"),
    ],
)
def test_both_copies_of_the_poses_are_checked(orbit_scene, tmp_path, cli, case, change, reason):
    def edit(files):
        files["sparse/images.bin"] = _edit_images_bin(files["sparse/images.bin"], change)

    path = _repack(orbit_scene.package_path, tmp_path / "p.tar.gz", edit)
    result = cli("validate", path, "--deep")
    assert result.exit_code == 4, result.output
    assert reason in _lines(result)["pose_copies"], result.output
    _clean(result)


def test_without_frames_bin_the_one_copy_is_checked(orbit_scene, tmp_path, cli):
    def edit(files):
        for name in ("sparse/frames.bin", "sparse/rigs.bin"):
            files.pop(name)
        files["sparse/images.bin"] = _edit_images_bin(
            files["sparse/images.bin"], lambda k, q, t: (q, t * np.nan if k == 0 else t)
        )

    result = cli("validate", _repack(orbit_scene.package_path, tmp_path / "p.tar.gz", edit))
    assert result.exit_code == 4 and "is not finite" in _lines(result)["pose_copies"], result.output
    _clean(result)


# --- 5. tar headers and member counts bounded before they are read ---------------------------


def _header(name: bytes, size: int, flag: bytes, magic: bytes = b"ustar\x0000") -> bytes:
    block = bytearray(512)
    block[0 : len(name)] = name
    block[100:108] = b"0000644\0"
    block[124:136] = b"%011o\0" % size
    block[156:157] = flag
    block[257 : 257 + len(magic)] = magic
    block[148:156] = b" " * 8
    block[148:156] = b"%06o\0 " % sum(block)
    return bytes(block)


def _bomb_header(path: Path, flag: bytes, declared: int) -> Path:
    """A tarball whose first header declares `declared` bytes of long name or PAX records, and
    holds them (zeros compress 1000:1): what took tarfile to 1000x the file's size in memory."""
    with open(path, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=6, mtime=0) as gz:
        gz.write(_header(b"././@LongLink" if flag == b"L" else b"PaxHeader", declared, flag))
        zeros = bytes(1 << 20)
        for _ in range(declared >> 20):
            gz.write(zeros)
    return path


def _peak_validate_mb(path: Path) -> tuple[int, str, float, float]:
    """Exit code, output, seconds and peak RSS (MB) of `d2p-data validate PATH` in a process
    of its own."""
    code = (
        "import resource, subprocess, sys, time\n"
        "t = time.perf_counter()\n"
        "p = subprocess.run([sys.executable, '-m', 'd2p_data', 'validate', sys.argv[1]], capture_output=True, "
        "text=True)\n"
        "print(p.returncode, time.perf_counter() - t, "
        "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)\n"
        "print(p.stdout + p.stderr)\n"
    )
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, cwd=REPO, check=True)
    first, _, output = done.stdout.partition("\n")
    rc, seconds, peak = first.split()
    return int(rc), output, float(seconds), float(peak)


@pytest.mark.parametrize(
    "flag, reason",
    [
        (b"L", "a GNU long-name header declares 1073741824 bytes; at most 65536 are read"),
        (b"x", "a PAX header declares 1073741824 bytes; at most 65536 are read"),
    ],
)
def test_a_huge_tar_header_is_refused_before_it_is_read(tmp_path, flag, reason):
    path = _bomb_header(tmp_path / "bomb.tar.gz", flag, 1 << 30)
    assert path.stat().st_size < 1_200_000
    rc, output, seconds, peak = _peak_validate_mb(path)
    assert rc == 4 and reason in output, output
    assert peak < 300, peak  # tarfile read the whole header: 1.03 GB
    assert seconds < 20, seconds


def test_a_flood_of_members_is_refused_before_unpacking(tmp_path):
    path = tmp_path / "dirs.tar.gz"
    with tarfile.open(path, "w:gz") as tar:  # the 200,000 in 940 KB, at a tenth of the size: the same rule
        for i in range(20_000):
            info = tarfile.TarInfo(f"orbit/d{i}")
            info.type = tarfile.DIRTYPE
            tar.addfile(info)
    assert path.stat().st_size < 150_000
    rc, output, seconds, peak = _peak_validate_mb(path)
    assert rc == 4 and "members (files, folders and links together)" in output, output
    assert "refused before unpacking" in output
    assert peak < 300 and seconds < 20, (peak, seconds)  # it made 200k folders in 6 min 20 s


# --- 6. causes named in the project's words ---------------------------------------------------


def _set_u32(data: bytes, offset: int, value: int) -> bytes:
    out = bytearray(data)
    struct.pack_into("<I", out, offset, value)
    return bytes(out)


@pytest.mark.parametrize(
    "case, reason",
    [
        ("camera", "image 1 (frame_00000.jpg) refers to camera 7, which cameras.bin does not hold"),
        ("track", "'s track refers to image 1142, which images.bin does not hold"),
        ("rig", "frames.bin: frame 1 refers to rig 9, which rigs.bin does not hold"),
        ("no rigs", "frames.bin without rigs.bin"),
    ],
)
def test_a_crafted_model_fails_with_its_cause(orbit_scene, tmp_path, cli, case, reason):
    def edit(files):
        if case == "camera":  # the first image record: u64 count, u32 id, 7 doubles, u32 camera
            files["sparse/images.bin"] = _set_u32(files["sparse/images.bin"], 8 + 4 + 56, 7)
        elif case == "track":  # the first point: u64 id, 3 doubles, 3 bytes, a double, u64 length
            files["sparse/points3D.bin"] = _set_u32(files["sparse/points3D.bin"], 8 + 43 + 8, 1142)
        elif case == "rig":  # the first frame: u32 id, u32 rig
            files["sparse/frames.bin"] = _set_u32(files["sparse/frames.bin"], 8 + 4, 9)
        else:
            files.pop("sparse/rigs.bin")

    start = time.perf_counter()
    result = cli("validate", _repack(orbit_scene.package_path, tmp_path / "m.tar.gz", edit))
    assert result.exit_code == 4 and time.perf_counter() - start < 30, result.output
    assert reason in _lines(result)["model"], result.output
    _clean(result)
