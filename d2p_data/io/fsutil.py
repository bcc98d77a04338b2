"""Crash-safe writes: everything is written to a temporary sibling and renamed into place."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import InputError, NoSpaceError

TMP_MARK = ".tmp-"


def temp_sibling(path: Path) -> Path:
    return path.with_name(f".{path.name}{TMP_MARK}{uuid.uuid4().hex[:8]}")


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False, default=str) + "\n")


def remove_path(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield an empty temporary directory; on success it replaces `path` as a whole.

    On an exception the temporary directory is removed and `path` is left untouched."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = temp_sibling(path) if path.exists() else None
    if old is not None:
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def remove_stale_temps(directory: Path) -> None:
    """Temporary siblings left by a killed process are never mistaken for outputs; clear them."""
    if not directory.is_dir():
        return
    for child in directory.iterdir():
        if child.name.startswith(".") and TMP_MARK in child.name:
            remove_path(child)


def ensure_writable_dir(path: Path) -> None:
    """Create `path` (and parents) and prove we can write there, or raise an InputError."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = temp_sibling(path / "probe")
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(
            f"output folder is not writable ({exc.strerror or exc})",
            path=path,
            hint="choose another --out folder or fix its permissions",
        ) from None


def require_free_space(folder: Path, needed: int, what: str) -> None:
    """Refuse a write that cannot fit, before it starts: COLMAP aborts the whole process when
    its database or an image write meets a full disk, leaving no error line and no state."""
    folder = Path(folder)
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if needed > free:
        raise NoSpaceError(f"no space left for {what}: it may take up to {needed >> 20} MB, {free >> 20} MB are free",
                           path=folder, hint="free some space (or build elsewhere) and rerun; finished stages are kept")


def tree_bytes(path: Path) -> int:
    """Bytes of the files under `path` (or of the file itself)."""
    path = Path(path)
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0


def is_disk_full(exc: BaseException) -> bool:
    import errno

    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def no_space_error(exc: OSError, fallback: Path) -> NoSpaceError:
    return NoSpaceError("no space left on device", path=exc.filename or fallback,
                        hint="free some space and rerun; finished stages are kept")


_held_locks: dict[Path, int] = {}


@contextlib.contextmanager
def exclusive_lock(path: Path, what: str) -> Iterator[None]:
    """An OS lock on `path` (flock: released by the kernel when the process dies) for as long
    as the block runs; a second process gets an InputError naming the holder's pid at once.
    Re-entrant within one process."""
    import fcntl

    path = Path(path).resolve()
    if path in _held_locks:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            raise InputError(f"{what} is being built by another process (pid {holder})", path=path.parent,
                             hint="wait for it to finish, or stop it; a crashed run releases the lock") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _held_locks[path] = fd
        try:
            yield
        finally:
            del _held_locks[path]
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
