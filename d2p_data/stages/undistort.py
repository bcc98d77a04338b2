"""undistort: gated model -> undistorted PINHOLE images and model, the form D2P consumes.

Reads: gated_model_dir, frames_dir. Writes: images_dir, sparse_dir.
Every image of sparse/ must be in images/ and every file of images/ in sparse/.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..errors import StageError
from ..io import colmap
from ..io.fsutil import atomic_dir, require_free_space, temp_sibling, tree_bytes
from ..io.images import list_images, strip_metadata
from ..log import get_logger
from ..options import runtime_option
from ..parallel import check_thread_option
from ..scene import SceneDir
from .base import StageResult

log = get_logger(__name__)
VERSION = 2


@dataclass(frozen=True, kw_only=True)
class UndistortOptions:
    num_threads: int = runtime_option(-1)
    """Threads for image warping (-1: the cores this process may use); never changes the result."""

    def __post_init__(self) -> None:
        check_thread_option(self.num_threads)


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.images_dir, scene.sparse_dir]


def check_consistent(recon, images_dir: Path) -> None:
    """Raise unless the model's images and the files of images_dir are the same set, all PINHOLE."""
    in_model = {recon.image(i).name for i in recon.reg_image_ids()}
    on_disk = {p.relative_to(images_dir).as_posix() for p in list_images(images_dir)}
    if in_model != on_disk:
        missing = sorted(in_model - on_disk)[:5]
        extra = sorted(on_disk - in_model)[:5]
        raise StageError(
            f"undistorted model and images disagree (missing files: {missing}, files not in the model: {extra})",
            path=images_dir,
        )
    bad = [c for c in colmap.camera_summaries(recon) if c["model"] != "PINHOLE"]
    if bad:
        raise StageError(f"undistorted cameras are not PINHOLE: {bad}", path=images_dir)


def run(scene: SceneDir, opts: UndistortOptions) -> StageResult:
    # Undistorted JPEGs are re-encoded at most a little larger than the frames; the model twice.
    require_free_space(
        scene.root,
        int(1.5 * tree_bytes(scene.frames_dir)) + 2 * tree_bytes(scene.gated_model_dir),
        "the undistorted images and model",
    )
    work = temp_sibling(scene.root / "undistort")
    work.mkdir(parents=True)
    try:
        with colmap.colmap_log(scene.stage_log_path("undistort")):
            images, sparse = colmap.undistort(scene.gated_model_dir, scene.frames_dir, work, opts.num_threads)
        recon = colmap.read_model(sparse)
        colmap.as_pinhole(recon)  # a camera chosen without distortion comes out as it went in
        check_consistent(recon, images)
        for path in list_images(images):
            # COLMAP's image writer adds EXIF; published images must carry no metadata.
            path.write_bytes(strip_metadata(path.read_bytes()))
        with atomic_dir(scene.sparse_dir) as tmp_sparse:
            colmap.write_model(recon, tmp_sparse)
            with atomic_dir(scene.images_dir) as tmp_images:
                os.rmdir(tmp_images)
                os.replace(images, tmp_images)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    # These are the new unmasked originals: the anonymise stage's saved copy is stale now.
    shutil.rmtree(scene.unmasked_images_dir, ignore_errors=True)
    cameras = colmap.camera_summaries(recon)
    log.info("undistort: %d PINHOLE images", recon.num_reg_images())
    return StageResult("done", {"images": recon.num_reg_images(), "cameras": len(cameras)}, record={"cameras": cameras})
