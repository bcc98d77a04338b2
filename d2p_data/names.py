"""The alphabet of published image names: names no list format can break.

A scene's image names travel through space-separated lists (`pairs.txt`), comma-separated
lists (the reference's `<scene>_image_pairs.txt`), HDF5 dataset names (`<key>_R`,
`<key1>-<key2>`) and command lines. A comma in a name cost the reference 9 of 44 pairs, a
space killed ingest at the package stage. So every published name is ASCII letters, digits,
`_`, `-` and `.`, starting with a letter, a digit or `_` (no leading dash: it reads as an
option). The frames stage gives every frame such a name and records the source's own name
beside it (`frames.json` `source_name`); `validate` refuses any other name.
"""

from __future__ import annotations

import re
import unicodedata

SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]*")
_UNSAFE_RUN = re.compile(r"[^A-Za-z0-9._-]+")


def is_safe(name: str) -> bool:
    return SAFE_NAME.fullmatch(name) is not None


def safe_stem(stem: str) -> str:
    """`stem` in the alphabet: accents folded (é -> e), every other run of unsafe characters
    one `_`, a leading `-` or `.` made `_`."""
    folded = unicodedata.normalize("NFKD", stem).encode("ascii", "ignore").decode("ascii")
    cleaned = _UNSAFE_RUN.sub("_", folded)
    if not cleaned:
        return "image"
    return "_" + cleaned[1:] if cleaned[0] in "-." else cleaned


def safe_stems(stems: list[str]) -> list[str]:
    """safe_stem of each, made unique in the given order and in any case (`a_b`, `a_b_2`, ...;
    `Case`, `case_2`); a safe stem keeps its name unless one before it differs only in case."""
    # Compared case-folded: `Case` and `case` are one file on a case-insensitive file system.
    taken = {s.casefold() for s in stems if is_safe(s)}
    out: list[str] = []
    used: set[str] = set()
    for stem in stems:
        name = stem if is_safe(stem) else safe_stem(stem)
        if name.casefold() in used or (name != stem and name.casefold() in taken):
            k = 2
            while f"{name}_{k}".casefold() in used or f"{name}_{k}".casefold() in taken:
                k += 1
            name = f"{name}_{k}"
        used.add(name.casefold())
        out.append(name)
    return out


def case_collisions(names) -> list[str]:
    """Names that differ only in case (`Case.jpg`, `case.jpg`): one file on a case-insensitive
    file system (macOS, Windows), so one image would overwrite the other."""
    seen: dict[str, str] = {}
    clashes = []
    for name in sorted(names):
        other = seen.setdefault(name.casefold(), name)
        if other != name:
            clashes.append(f"{other} / {name}")
    return clashes
