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

from ..errors import InputError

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
