"""The published form of a working scene: what the package stage puts in the tarball, and what
validate compares a scene's existing tarball with to tell a stale package. One home, so the
two can never disagree about which files a package holds or what its scene.json says.
"""

from __future__ import annotations

import json
from pathlib import Path

from . import protocol
from .io.hashing import canonical_json
from .io.images import list_images
from .io.package import manifest_text
from .protocol import anonymisation_record
from .scene import SceneDir


def published_meta(meta: dict) -> dict:
    """scene.json as published: provenance, options, stats; no local paths, no times."""
    source = meta.get("source", {})
    return {
        "schema": protocol.SCENE_SCHEMA,
        "name": meta["name"],
        "category": meta["category"],
        "tool": meta["tool"],
        "source": {
            "name": Path(source.get("path", "")).name,
            "kind": source.get("kind"),
            "sha256": source.get("sha256"),
            "bytes": source.get("bytes"),
            "duration_s": source.get("duration_s"),
            "size": source.get("size"),
            # what the video declared and what was published (an HDR source tone-mapped)
            **({"colour": source["colour"]} if source.get("colour") else {}),
        },
        "device": meta.get("device", "unknown"),
        "licence": meta.get("licence", "unknown"),
        "anonymisation": anonymisation_record(meta),
        "options": meta.get("options", {}),
        "stats": {k: v for k, v in meta.get("stats", {}).items() if k != "package"},
        "gate": meta.get("gate"),
        "cameras": meta.get("cameras"),
    }


def published_files(scene: SceneDir, meta: dict, *, include_masks: bool) -> dict[str, bytes | Path]:
    """Member name (below the scene folder) -> bytes or the working file it is copied from,
    for every member of the scene's package, MANIFEST.sha256 included. meta: published_meta's."""
    files: dict[str, bytes | Path] = {}
    for path in list_images(scene.images_dir):
        files[f"{protocol.IMAGES_DIR}/{path.name}"] = path
    for path in sorted(scene.sparse_dir.iterdir()):
        if path.is_file():
            files[f"{protocol.SPARSE_DIR}/{path.name}"] = path
    files[protocol.PAIRS_FILE] = scene.pairs_path
    files[protocol.PAIRS_RECORD_FILE] = scene.pairs_json_path
    if include_masks and scene.masks_dir.is_dir():
        for path in list_images(scene.masks_dir):
            files[f"{protocol.MASKS_DIR}/{path.name}"] = path
    files[protocol.SCENE_FILE] = (
        json.dumps(json.loads(canonical_json(meta)), indent=2, sort_keys=True) + "\n"
    ).encode()
    files[protocol.MANIFEST_FILE] = manifest_text(files).encode()
    return files
