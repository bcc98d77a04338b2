"""Undistortion of a model and its images to PINHOLE (the form the benchmark reads).

COLMAP's undistorter writes from its worker threads, so it runs in a child process
(_isolated.py), and what it wrote is read back: its writers do not check their streams, and
a full disk or a file-size limit left short files behind a successful call.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from ...errors import StageError
from ...parallel import resolve_threads
from ..model_files import check_binary_model
from ._isolated import run_isolated, write_failure
from ._runtime import _pycolmap
from .model import cameras_in_use, undistort_options


def undistort(model_dir: Path, image_dir: Path, work_dir: Path, num_threads: int) -> tuple[Path, Path]:
    """Undistort to PINHOLE; returns (images folder, sparse folder) inside work_dir."""
    pc = _pycolmap()
    recon = pc.Reconstruction(model_dir)
    each = [undistort_options(recon.cameras[cid]) for cid in cameras_in_use(recon)]
    options = each[0] if each else pc.UndistortCameraOptions()
    if len({o.max_image_size for o in each}) > 1:
        raise StageError(
            "fisheye cameras of several sizes cannot share one undistortion: use one shared camera", path=model_dir
        )
    # COLMAP writes the images from its worker threads: in a process of its own (_isolated.py)
    run_isolated(
        "undistortion:_undistort_images",
        {
            "work_dir": work_dir,
            "model_dir": model_dir,
            "image_dir": image_dir,
            "options": options,
            "num_threads": num_threads,
        },
        what="undistortion",
        folder=work_dir,
    )
    images, sparse = work_dir / "images", work_dir / "sparse"
    if not images.is_dir() or not sparse.is_dir():
        raise StageError("COLMAP undistortion wrote no images/sparse folders", path=work_dir)
    # COLMAP's writers do not check their streams: a full disk or a file-size limit leaves files short

    short = check_binary_model(sparse) + [
        f"{p.name} ends before its end marker" for p in sorted(images.iterdir()) if p.is_file() and not _ends_whole(p)
    ]
    if short:
        raise write_failure(work_dir, "undistorting", "; ".join(short[:2]))
    for extra in ("stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"):
        target = work_dir / extra
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    return images, sparse


def _ends_whole(path: Path) -> bool:
    """A JPEG ends with its EOI marker, a PNG with its IEND chunk (a cut write does not)."""
    with open(path, "rb") as fh:
        fh.seek(max(0, path.stat().st_size - 12))
        tail = fh.read()
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        return tail.endswith(b"\xff\xd9")
    if suffix == ".png":
        return tail[-8:-4] == b"IEND"
    return True


def _undistort_images(work_dir: Path, model_dir: Path, image_dir: Path, options, num_threads: int, on_progress) -> None:
    _pycolmap().undistort_images(
        work_dir,
        model_dir,
        image_dir,
        output_type="COLMAP",
        undistort_options=options,
        num_threads=resolve_threads(num_threads),
    )
