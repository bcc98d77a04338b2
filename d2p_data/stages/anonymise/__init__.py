"""anonymise: mask every person in every published image, keep statues.

Reads: images_dir (the undistorted images, moved once to unmasked_images_dir so that a rerun
with other options starts from the originals), sparse_dir (where static 3D structure is).
Writes: images_dir (anonymised), masks_dir (one PNG per image), report_dir/anonymise.json and
report_dir/anonymise.html (contact sheet for review), scene.json `anonymisation`.

Masks follow easy-anon's polarity, so masks of either tool are interchangeable:
**0 (black) = masked (a person), 255 (white) = kept.**

Per image: faces (CenterFace), whole persons (YOLOv5s-seg at each of `person_sizes`, union),
an optional external tool's masks (e.g. easy-anon), manual `overrides`. Every image is
detected first; then `decide_scene` judges *objects*: a person detection and its detections in
the other images, linked by the SfM points they share. An object is static structure (a
statue) when it has `statue_min_points` points seen in `statue_min_views` images, is detected
in two images or more, most of its points' views in the other images lie inside a detection
there (a statue is detected in every view; the points inside a passer-by's box are the
background behind it, undetected elsewhere), and its points' tracks and parallax are like the
scene's (a companion moving with the camera has no parallax). Every detection of the object
gets that decision, so one statue is never half masked; the evidence and the rule that decided
are recorded per region. Kept detections are listed for review. A person standing still the
whole video looks static too — which is why the list and the contact sheet exist, and why
`overrides` can force a mask.

Fails closed: a missing model raises MissingDependencyError (exit 3); the package stage
refuses a scene that asked for anonymisation and did not get it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ...errors import InputError, StageError
from ...io import colmap
from ...io.colmap import ImagePoints
from ...io.fsutil import atomic_dir, atomic_write_json
from ...io.images import list_images
from ...log import get_logger, progress
from ...options import options_to_dict
from ...scene import SceneDir
from ...weights import cache
from ..base import StageResult
from .detection import Detectors, detect_image, run_external
from .options import BACKENDS, DETECTOR_MODELS, AnonymiseOptions
from .regions import SceneImage, apply_fill, decide_scene, final_mask
from .review import write_contact_sheet

log = get_logger(__name__)
VERSION = 5  # 5: CenterFace with its weights as constants (faces may move by rounding); 4: zoom tiles merged

__all__ = ["BACKENDS", "DETECTOR_MODELS", "VERSION", "AnonymiseOptions", "check_models", "outputs", "run"]


def check_models(opts: AnonymiseOptions) -> None:
    """The detectors' model files are present (checked before any stage of a run starts)."""
    if not opts.enabled:
        return
    cache.require(
        (model for backend, model in DETECTOR_MODELS.items() if backend in opts.backend_list),
        group="people",
        otherwise=" (a scene with no people needs none: pass --no-anonymise, or set "
        "anonymise: false in its manifest entry)",
    )


def outputs(scene: SceneDir) -> list[Path]:
    if not scene.read_meta().get("anonymise", True):
        return [scene.images_dir]
    return [scene.images_dir, scene.masks_dir, scene.anonymise_report_path]


def _read(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise StageError("cannot read image", path=path)
    return bgr


def _originals(scene: SceneDir) -> Path:
    """The undistorted images before masking. Moved aside once; undistort removes the copy when
    it writes new images, so a rerun never masks already-masked pixels."""
    originals = scene.unmasked_images_dir
    if not originals.is_dir():
        if not scene.images_dir.is_dir():
            raise StageError(
                "no undistorted images to anonymise", path=scene.images_dir, hint="run the undistort stage first"
            )
        originals.parent.mkdir(parents=True, exist_ok=True)
        scene.images_dir.rename(originals)
    return originals


def run(scene: SceneDir, opts: AnonymiseOptions) -> StageResult:
    import cv2

    if not opts.enabled:
        record = {
            "applied": False,
            "requested": False,
            "reason": "anonymise: false recorded for this scene (no people in it)",
        }
        return StageResult("done", {"applied": False}, record={"anonymisation": record})

    detectors = Detectors(opts)  # fails closed (exit 3) before anything moves when a model is missing
    originals = _originals(scene)
    recon = colmap.read_model(scene.sparse_dir)
    points = colmap.image_points(recon)
    projections = colmap.image_projections(recon)  # where the static structure lies in each view
    paths = list_images(originals)
    names = [p.name for p in paths]
    unknown = sorted(set(opts.overrides) - set(names))
    if unknown:
        raise InputError(
            f"anonymise overrides name images the scene does not have: {unknown[:3]}", hint="use the names in images/"
        )
    external = run_external(opts.external_command, originals, names) if "external" in opts.backend_list else {}
    # Detect in every image first: the statue rule decides per object, across the images.
    images = []
    for path in progress(paths, desc="anonymise: detect", unit="image"):
        bgr = _read(path)
        h, w = bgr.shape[:2]
        ext = external.get(path.name)
        if ext is not None and ext.shape != (h, w):
            raise StageError(f"external mask is {ext.shape[1]}x{ext.shape[0]}, image {w}x{h}", path=path)
        override = opts.overrides.get(path.name, {})
        images.append(
            SceneImage(
                path.name,
                detect_image(bgr, detectors, override=override, external=ext),
                points.get(path.name, ImagePoints.empty()),
                override,
                (h, w),
                projections.get(path.name),  # None: an unregistered image, no geometry (fail closed)
            )
        )
    decide_scene(images, opts)
    per_image, kept_for_review = [], []
    masked_fraction = []
    with atomic_dir(scene.images_dir) as out_images, atomic_dir(scene.masks_dir) as out_masks:
        for path, image in zip(progress(paths, desc="anonymise: mask", unit="image"), images):
            bgr, regions = _read(path), image.regions
            mask = final_mask(regions, image.shape, opts)
            masked_fraction.append(float(mask.mean()))
            cv2.imwrite(str(out_masks / f"{path.stem}.png"), np.where(mask, 0, 255).astype(np.uint8))
            if mask.any():
                encoded = cv2.imencode(
                    path.suffix,
                    apply_fill(bgr, mask, opts),
                    [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else [],
                )[1]
                (out_images / path.name).write_bytes(encoded.tobytes())
            else:
                shutil.copyfile(path, out_images / path.name)  # untouched pixels keep their bytes
            entry = {
                "image": path.name,
                "masked_fraction": round(float(mask.mean()), 5),
                "regions": [r.record() for r in regions],
            }
            per_image.append(entry)
            kept_for_review += [{"image": path.name, **r.record()} for r in regions if r.kept]
    scene.report_dir.mkdir(parents=True, exist_ok=True)
    report = {
        "options": options_to_dict(opts),
        "models": detectors.models,
        "images": per_image,
        "kept_for_review": kept_for_review,
        "polarity": "masks/*.png: 0 = masked (person), 255 = kept, as easy-anon",
    }
    atomic_write_json(scene.anonymise_report_path, json.loads(json.dumps(report, default=list)))
    write_contact_sheet(scene, originals, per_image)
    with_people = sum(1 for e in per_image if e["masked_fraction"] > 0)
    record = {
        "applied": True,
        "requested": True,
        "backends": opts.backend_list,
        "models": detectors.models,
        "fill": opts.fill,
        "fill_color": list(opts.fill_color),
        "images": len(per_image),
        "images_masked": with_people,
        "kept_for_review": len(kept_for_review),
        "mask_polarity": "0 = masked, 255 = kept",
    }
    stats = {
        "images": len(per_image),
        "images_masked": with_people,
        "regions": sum(len(e["regions"]) for e in per_image),
        "kept_for_review": len(kept_for_review),
        "mean_masked_fraction": round(float(np.mean(masked_fraction)) if masked_fraction else 0.0, 5),
    }
    log.info(
        "anonymise: %d/%d images masked, %d detections kept as static structure (review %s)",
        with_people,
        len(per_image),
        len(kept_for_review),
        scene.contact_sheet_path,
    )
    return StageResult("done", stats, record={"anonymisation": record})
