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
    """safe_stem of each, made unique in the given order (`a_b`, `a_b_2`, ...); a stem that is
    already safe keeps its name."""
    taken = {s for s in stems if is_safe(s)}
    out: list[str] = []
    used: set[str] = set()
    for stem in stems:
        name = stem if is_safe(stem) else safe_stem(stem)
        if name in used or (name != stem and name in taken):
            k = 2
            while f"{name}_{k}" in used or f"{name}_{k}" in taken:
                k += 1
            name = f"{name}_{k}"
        used.add(name)
        out.append(name)
    return out
