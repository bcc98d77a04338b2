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


def read_pairs(path: Path) -> list[Pair]:
    """`name1 name2` lines (blank lines skipped); any other line is an input error."""
    pairs = []
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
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
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        fields = line.strip().split(",")
        if len(fields) != 2:
            raise InputError(f"line {number} is not 'key1,key2': {line.strip()!r}", path=path)
        pairs.append((key_name(fields[0]), key_name(fields[1])))
    return pairs
