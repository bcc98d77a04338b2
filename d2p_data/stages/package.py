"""package: one deterministic tarball per scene, with a sha256 manifest of every member.

Reads: images_dir, sparse_dir, pairs_path, pairs_json_path, masks_dir (if any), scene.json.
Writes: package_path (dist/<scene>.tar.gz).

Fails closed: a scene that asked to be anonymised and was not is not packaged. The tarball
is validated (every check of `d2p-data validate`) before it is renamed into place.
The published scene.json holds provenance without machine-specific paths or times, so the
same scene gives a byte-identical tarball.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

from .. import protocol
from ..io.fsutil import require_free_space, temp_sibling
from ..io.hashing import sha256_file
from ..io.package import write_tarball
from ..log import get_logger
from ..publication import published_files, published_meta
from ..scene import SceneDir
from ..validate import validate_tarball
from .base import StageResult

log = get_logger(__name__)
VERSION = 2  # 2: the source's colour record is published


@dataclass(frozen=True, kw_only=True)
class PackageOptions:
    include_masks: bool = True
    """Put the anonymisation masks (masks/) into the tarball when the scene has them."""


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.package_path]


def run(scene: SceneDir, opts: PackageOptions) -> StageResult:
    meta = published_meta(scene.read_meta())
    if not protocol.may_publish(meta["anonymisation"]):
        return StageResult(
            "rejected",
            {"packaged": False},
            "scene is not anonymised: people must be masked before a scene is published "
            "(run the anonymise stage; for a scene without people set 'anonymise: false' "
            "in its manifest entry or pass --no-anonymise)",
        )
    files = published_files(scene, meta, include_masks=opts.include_masks)
    # The tarball (about the size of its files), and its validation unpacks it once more.
    payload = sum(len(v) if isinstance(v, bytes) else v.stat().st_size for v in files.values())
    require_free_space(scene.root, int(1.1 * payload), "the package")
    require_free_space(Path(tempfile.gettempdir()), int(1.1 * payload), "validating the package")
    scene.dist_dir.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(scene.package_path)
    try:
        write_tarball(tmp, scene.name, files)
        report = validate_tarball(tmp, deep=True)
        if not report.passed:
            failed = "; ".join(f"{c.name}: {c.detail}" for c in report.checks if not c.passed)
            return StageResult("rejected", {"packaged": False}, f"package fails validation: {failed}")
        tmp.replace(scene.package_path)
    finally:
        tmp.unlink(missing_ok=True)
    digest = sha256_file(scene.package_path)
    log.info("package: %s (%d members, sha256 %s)", scene.package_path, len(files), digest[:12])
    return StageResult(
        "done", {"packaged": True, "members": len(files), "sha256": digest, "bytes": scene.package_path.stat().st_size}
    )
