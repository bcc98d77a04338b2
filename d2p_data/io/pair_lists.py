"""Pair list files, read and written here only.

* `pairs.txt` (d2p-data, and COLMAP's `match_pairs_file`): `name1 name2` per line, in the
  order the pairs were drawn.
* `<scene>_image_pairs.txt` (the D2P reference's fixed list): `key1,key2` per line with
  Windows-style image keys (`images\\frame_00012.jpg`, reference_layout.image_key).

Names are in d2p_data/names.py's alphabet, so neither separator can occur inside one.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from ..errors import InputError
from .fsutil import atomic_write_text
from .reference_layout import image_key, key_name

Pair = tuple[str, str]


def pairs_text(pairs: Iterable[Pair]) -> str:
    return "".join(f"{a} {b}\n" for a, b in pairs)


def write_pairs(path: Path, pairs: Iterable[Pair]) -> None:
    atomic_write_text(path, pairs_text(pairs))


MAX_LIST_BYTES = 64 << 20  # 250 pairs of a scene take 10 kB; a million pairs fit


def _lines(path: Path) -> list[str]:
    path = Path(path)
    if path.stat().st_size > MAX_LIST_BYTES:
        raise InputError(f"pair list larger than {MAX_LIST_BYTES >> 20} MiB", path=path)
    try:
        return path.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise InputError("pair list is not UTF-8 text", path=path) from None


def repeated_pairs(pairs: Iterable[Pair]) -> list[str]:
    """Pairs listed more than once (in either order) or pairing an image with itself: each
    would be scored again, weighing its pair twice in the mAA."""
    seen: set[frozenset[str]] = set()
    out = []
    for a, b in pairs:
        key = frozenset((a, b))
        if a == b or key in seen:
            out.append(f"{a} {b}")
        seen.add(key)
    return out


def read_pairs(path: Path) -> list[Pair]:
    """`name1 name2` lines (blank lines skipped); any other line is an input error."""
    pairs = []
    for number, line in enumerate(_lines(path), 1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 2:
            raise InputError(f"line {number} is not 'name1 name2': {line.strip()!r}", path=path)
        pairs.append((fields[0], fields[1]))
    return pairs


def reference_pairs_text(pairs: Iterable[Pair]) -> str:
    return "".join(f"{image_key(a)},{image_key(b)}\n" for a, b in pairs)


def read_reference_pairs(path: Path) -> list[Pair]:
    """The reference's `key1,key2` lines, as image names."""
    pairs = []
    for number, line in enumerate(_lines(path), 1):
        if not line.strip():
            continue
        fields = line.strip().split(",")
        if len(fields) != 2:
            raise InputError(f"line {number} is not 'key1,key2': {line.strip()!r}", path=path)
        pairs.append((key_name(fields[0]), key_name(fields[1])))
    return pairs
