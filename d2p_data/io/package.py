"""Deterministic tarballs and their safe inspection.

Writing: members sorted, mtime 0, owner 0/0 without names, modes 0644/0755, gzip header
without time or file name, so the same files give a byte-identical tarball.
Reading: nothing in a tarball is trusted. Absolute paths, '..', links, devices, FIFOs and
oversized members are refused, and files are written one by one to paths checked to lie
inside the target folder (tarfile.extractall is never used).
"""

from __future__ import annotations

import gzip
import hashlib
import io
import tarfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from ..errors import InputError

MANIFEST_NAME = "MANIFEST.sha256"
MAX_MEMBER_BYTES = 2 << 30
MAX_TOTAL_BYTES = 32 << 30


def manifest_text(files: dict[str, bytes | Path]) -> str:
    """sha256sum format: '<hex>  <relative path>' per line, sorted by path."""
    lines = []
    for name in sorted(files):
        data = files[name]
        digest = hashlib.sha256(data if isinstance(data, bytes) else Path(data).read_bytes()).hexdigest()
        lines.append(f"{digest}  {name}\n")
    return "".join(lines)


def parse_manifest(text: str) -> dict[str, str]:
    out = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64:
            raise InputError(f"{MANIFEST_NAME} line {number} is not '<sha256>  <path>'")
        out[name] = digest
    return out


def _info(name: str, size: int, is_dir: bool) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size = 0 if is_dir else size
    info.type = tarfile.DIRTYPE if is_dir else tarfile.REGTYPE
    info.mode = 0o755 if is_dir else 0o644
    info.mtime = 0
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def write_tarball(path: Path, top: str, files: dict[str, bytes | Path]) -> None:
    """Write `files` (relative name -> bytes or a file) under the folder `top` in a .tar.gz."""
    dirs = {str(parent) for name in files for parent in PurePosixPath(name).parents if str(parent) != "."}
    entries = sorted([(d, None) for d in dirs] + list(files.items()), key=lambda kv: kv[0])
    with open(path, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0,
                                                compresslevel=6) as gz, \
            tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
        tar.addfile(_info(top, 0, True))
        for name, data in entries:
            member = f"{top}/{name}"
            if data is None:
                tar.addfile(_info(member, 0, True))
                continue
            blob = data if isinstance(data, bytes) else Path(data).read_bytes()
            tar.addfile(_info(member, len(blob), False), io.BytesIO(blob))


@dataclass
class UnpackReport:
    top: str | None
    problems: list[str]


def safe_unpack(tarball: Path, dest: Path, *, max_member: int = MAX_MEMBER_BYTES,
                max_total: int = MAX_TOTAL_BYTES) -> UnpackReport:
    """Unpack regular files and folders only; every refused member is reported, none written."""
    problems: list[str] = []
    tops: set[str] = set()
    total = 0
    dest = dest.resolve()
    try:
        tar = tarfile.open(tarball, mode="r:*")
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise InputError(f"not a readable tarball ({exc})", path=tarball) from None
    with tar:
        try:
            members = tar.getmembers()
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise InputError(f"tarball is corrupt or truncated ({exc})", path=tarball) from None
        for m in members:
            name = m.name
            parts = PurePosixPath(name).parts
            if name.startswith("/") or PurePosixPath(name).is_absolute() or ":" in (parts[0] if parts else ""):
                problems.append(f"absolute member path refused: {name}")
                continue
            if ".." in parts or not parts:
                problems.append(f"member path with '..' refused: {name}")
                continue
            if m.issym() or m.islnk():
                problems.append(f"link member refused: {name} -> {m.linkname}")
                continue
            if not (m.isfile() or m.isdir()):
                problems.append(f"special member (device, FIFO) refused: {name}")
                continue
            if m.size > max_member:
                problems.append(f"oversized member refused: {name} ({m.size} bytes)")
                continue
            total += m.size
            if total > max_total:
                problems.append("tarball content exceeds the size limit; stopped")
                break
            tops.add(parts[0])
            target = (dest / name).resolve()
            if dest not in target.parents and target != dest:
                problems.append(f"member escapes the target folder: {name}")
                continue
            if m.isdir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            source = tar.extractfile(m)
            if source is None:
                problems.append(f"member without data: {name}")
                continue
            with source, open(target, "wb") as out:
                while chunk := source.read(1 << 20):
                    out.write(chunk)
    if len(tops) > 1:
        problems.append(f"members under several top-level folders: {sorted(tops)}")
    return UnpackReport(next(iter(tops)) if len(tops) == 1 else None, problems)
