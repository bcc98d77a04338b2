"""anonymise: mask every person in every published image, keep statues.

Reads: images_dir (the undistorted images, moved once to unmasked_images_dir so that a rerun
with other options starts from the originals), sparse_dir (where static 3D structure is).
Writes: images_dir (anonymised), masks_dir (one PNG per image), report_dir/anonymise.json and
report_dir/anonymise.html (contact sheet for review), scene.json `anonymisation`.

Masks follow easy-anon's polarity, so masks of either tool are interchangeable:
**0 (black) = masked (a person), 255 (white) = kept.**

Per image: faces (CenterFace), whole persons (YOLOv5s-seg at each of `person_sizes`, union),
an optional external tool's masks (e.g. easy-anon), manual `overrides`. A detection is judged
*static structure* (a statue) when SfM reconstructs its pixels at least as well as the rest of
the image: at least `statue_min_points` points seen in `statue_min_views` images inside its
mask, at a density, median track length and median parallax no lower than the image's (each
by its own ratio option). A passer-by gets few, short, low-parallax tracks, and only while it
happens to move with the camera; the subject of a statue scene is its best-reconstructed part. Such detections are left
unmasked and listed for review. A person standing still the whole video looks static too —
which is why the list and the contact sheet exist, and why `overrides` can force a mask.

Fails closed: a missing model raises MissingDependencyError (exit 3); the package stage
refuses a scene that asked for anonymisation and did not get it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..errors import InputError, StageError
from ..io.fsutil import atomic_dir, atomic_write_json
from ..io.images import list_images
from ..log import get_logger, progress
from ..options import options_to_dict
from ..scene import SceneDir
from .base import StageResult

log = get_logger(__name__)
VERSION = 1
BACKENDS = ("faces", "persons", "external")
NO_POINTS = (np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0))


@dataclass(frozen=True, kw_only=True)
class AnonymiseOptions:
    enabled: bool = field(default=True, metadata={"cli": False})
    """Set from the scene's `anonymise:` entry (false = no people in it, recorded in scene.json); not an option to set by hand."""
    backends: str = "faces,persons"
    """Detectors whose masks are united, comma separated: faces (CenterFace), persons (YOLOv5s-seg), external (external_command)."""
    face_threshold: float = 0.3
    """CenterFace heatmap threshold (deface uses 0.2: more faces, more false alarms)."""
    face_grow: float = 1.3
    """Face ellipses are the detected box grown by this factor (hair, ears, chin)."""
    person_threshold: float = 0.25
    """YOLO person score threshold (objectness x p(person))."""
    person_sizes: tuple[int, ...] = (640, 1280)
    """Inference sizes (long side, px) whose person masks are united: small sizes catch close people, large ones distant people."""
    dilate: float = 0.005
    """Grow the final mask by this fraction of the image's long side."""
    fill: Literal["solid", "blur", "average_border"] = "solid"
    """How masked pixels are replaced: solid colour (as D2P), Gaussian blur (kernel = long side / 10), or each region's border colour."""
    fill_color: tuple[int, ...] = (0, 0, 0)
    """RGB colour of the solid fill."""
    statue_min_points: int = 15
    """A detection with at least this many well-observed SfM points inside is static structure (a statue) and stays unmasked; 0 masks every detection."""
    statue_min_views: int = 4
    """SfM points count for the statue rule only when seen in at least this many images."""
    statue_min_density: float = 0.5
    """... their density inside the detection is at least this times the image's average ..."""
    statue_min_track_ratio: float = 1.0
    """... the median number of views of the points inside is at least this times the image's median ..."""
    statue_min_parallax_ratio: float = 1.0
    """... and their median parallax (widest angle between viewing rays) at least this times the image's median."""
    external_command: str = ""
    """Command for the external backend, run once per scene with {input} (image folder) and {output} (mask folder, PNG per image stem, 0 = masked), e.g. an easy-anon call."""
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    """onnxruntime execution providers in order of preference (CUDAExecutionProvider where available)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Per image (manifest only): {image: {mask: [[x1, y1, x2, y2], ...], keep: [[x1, y1, x2, y2], ...]}}: boxes always masked; detections centred in a keep box stay unmasked."""

    def __post_init__(self) -> None:
        unknown = [b for b in self.backend_list if b not in BACKENDS]
        if unknown or not self.backend_list:
            raise ValueError(f"backends must be a comma separated choice of {', '.join(BACKENDS)}")
        if "external" in self.backend_list and not self.external_command:
            raise ValueError("the external backend needs external_command")
        if not self.person_sizes or any(s < 64 for s in self.person_sizes):
            raise ValueError("person_sizes must be sizes >= 64")
        if len(self.fill_color) != 3 or any(not 0 <= c <= 255 for c in self.fill_color):
            raise ValueError("fill_color must be three values 0..255")
        for image, entry in self.overrides.items():
            if not isinstance(entry, dict) or set(entry) - {"mask", "keep"}:
                raise ValueError(f"overrides[{image!r}] must be a mapping with 'mask' and/or 'keep' box lists")
            for kind, boxes in entry.items():
                if not isinstance(boxes, (list, tuple)) or any(
                        not isinstance(b, (list, tuple)) or len(b) != 4 or b[2] <= b[0] or b[3] <= b[1] for b in boxes):
                    raise ValueError(f"overrides[{image!r}].{kind} must be [[x1, y1, x2, y2], ...] with x2 > x1, y2 > y1")

    @property
    def backend_list(self) -> list[str]:
        return [b.strip() for b in self.backends.split(",") if b.strip()]


def outputs(scene: SceneDir) -> list[Path]:
    if not scene.read_meta().get("anonymise", True):
        return [scene.images_dir]
    return [scene.images_dir, scene.masks_dir, scene.anonymise_report_path]


# ---------------------------------------------------------------- decisions


@dataclass
class Region:
    kind: str  # face | person | external | forced
    box: tuple[int, int, int, int]
    score: float
    model: str
    points: int = 0
    density_ratio: float = 0.0
    views_ratio: float = 0.0
    parallax_ratio: float = 0.0
    kept: str | None = None  # why it stays unmasked: "static" (SfM) or "manifest"
    mask: np.ndarray | None = field(default=None, repr=False)  # bool, the box's region

    def record(self) -> dict:
        return {"kind": self.kind, "box": list(self.box), "score": round(self.score, 3), "model": self.model,
                "sfm_points": self.points, "density_ratio": round(self.density_ratio, 2),
                "views_ratio": round(self.views_ratio, 2), "parallax_ratio": round(self.parallax_ratio, 2),
                "kept": self.kept}


def _box_int(box, w: int, h: int) -> tuple[int, int, int, int]:
    x1, y1, x2, y2 = box
    return (int(max(0, np.floor(x1))), int(max(0, np.floor(y1))), int(min(w, np.ceil(x2))), int(min(h, np.ceil(y2))))


@dataclass(frozen=True)
class Support:
    """How well SfM reconstructs the pixels of a detection, relative to the whole image."""

    points: int  # points inside seen in >= statue_min_views images
    density_ratio: float  # their density inside / the image's
    views_ratio: float  # median track length inside / the image's
    parallax_ratio: float  # median parallax inside / the image's


def static_support(region: Region, points: tuple[np.ndarray, np.ndarray, np.ndarray], opts: AnonymiseOptions,
                   image_area: int) -> Support:
    xy, views, parallax = points
    if len(xy) == 0:
        return Support(0, 0.0, 0.0, 0.0)
    x1, y1, x2, y2 = region.box
    ix, iy = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    inside = (ix >= x1) & (ix < x2) & (iy >= y1) & (iy < y2)
    if region.mask is not None:
        sel = np.flatnonzero(inside)
        inside[sel] = region.mask[iy[sel] - y1, ix[sel] - x1]
        area = int(region.mask.sum())
    else:
        area = (x2 - x1) * (y2 - y1)
    good = views >= opts.statue_min_views
    n = int((inside & good).sum())
    if not inside.any() or not good.any():
        return Support(n, 0.0, 0.0, 0.0)
    density = (n / max(area, 1)) / (good.sum() / image_area)
    views_ratio = float(np.median(views[inside]) / max(np.median(views), 1))
    parallax_ratio = float(np.median(parallax[inside]) / max(np.median(parallax), 1e-6))
    return Support(n, float(density), views_ratio, parallax_ratio)


def is_static(s: Support, opts: AnonymiseOptions) -> bool:
    """The subject of a scene is reconstructed at least as well as the rest of the image: many
    points, seen as often and with as wide a baseline as the image's typical point. A passer-by
    gets few, short, low-parallax tracks (only while it happens to move with the camera)."""
    return (opts.statue_min_points > 0 and s.points >= opts.statue_min_points
            and s.density_ratio >= opts.statue_min_density and s.views_ratio >= opts.statue_min_track_ratio
            and s.parallax_ratio >= opts.statue_min_parallax_ratio)


def _inside(box, keep_boxes) -> bool:
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return any(k[0] <= cx <= k[2] and k[1] <= cy <= k[3] for k in keep_boxes)


def decide(regions: list[Region], points: tuple[np.ndarray, np.ndarray, np.ndarray], override: dict, opts: AnonymiseOptions,
           shape: tuple[int, int]) -> None:
    """Mark the regions that stay unmasked: inside a manifest keep box, or backed by static SfM structure."""
    h, w = shape
    keep_boxes = override.get("keep", [])
    for r in regions:
        if r.kind in ("forced", "external"):  # a manifest box or another tool's mask: always masked
            continue
        support = static_support(r, points, opts, h * w)
        r.points, r.density_ratio = support.points, support.density_ratio
        r.views_ratio, r.parallax_ratio = support.views_ratio, support.parallax_ratio
        if _inside(r.box, keep_boxes):
            r.kept = "manifest"
        elif is_static(support, opts):
            r.kept = "static"
    # A face inside a kept person (a statue's face) is kept with it, unless it is also inside a
    # person detection that is masked: then the evidence conflicts and privacy wins.
    kept_people = [r.box for r in regions if r.kind == "person" and r.kept]
    masked_people = [r.box for r in regions if r.kind == "person" and not r.kept]
    for r in regions:
        if (r.kind == "face" and not r.kept and _inside(r.box, kept_people)
                and not _inside(r.box, masked_people)):
            r.kept = "static"


def final_mask(regions: list[Region], shape: tuple[int, int], opts: AnonymiseOptions) -> np.ndarray:
    """True where pixels are masked: every region not kept, dilated."""
    import cv2
    h, w = shape
    mask = np.zeros(shape, bool)
    for r in regions:
        if r.kept:
            continue
        x1, y1, x2, y2 = r.box
        if r.mask is None:
            mask[y1:y2, x1:x2] = True
        else:
            mask[y1:y2, x1:x2] |= r.mask
    radius = int(round(opts.dilate * max(h, w)))
    if radius > 0 and mask.any():
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        mask = cv2.dilate(mask.astype(np.uint8), kernel) > 0
    return mask


def apply_fill(bgr: np.ndarray, mask: np.ndarray, opts: AnonymiseOptions) -> np.ndarray:
    import cv2
    out = bgr.copy()
    if not mask.any():
        return out
    if opts.fill == "solid":
        out[mask] = opts.fill_color[::-1]
    elif opts.fill == "blur":
        k = max(3, (max(bgr.shape[:2]) // 10) | 1)
        blurred = cv2.GaussianBlur(bgr, (k, k), 0)
        out[mask] = blurred[mask]
    else:  # average_border: each connected region takes the mean colour of the ring around it
        count, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
        ring_kernel = np.ones((5, 5), np.uint8)
        for label in range(1, count):
            region = labels == label
            ring = (cv2.dilate(region.astype(np.uint8), ring_kernel) > 0) & ~mask
            colour = bgr[ring].mean(axis=0) if ring.any() else np.zeros(3)
            out[region] = np.round(colour).astype(np.uint8)
    return out


# ---------------------------------------------------------------- detectors


class Detectors:
    """The configured backends, loaded once per run (models resolved through the registry)."""

    def __init__(self, opts: AnonymiseOptions):
        from ..models import registry
        self.opts = opts
        self.faces = self.persons = None
        self.models: list[dict] = []
        if "faces" in opts.backend_list:
            from ..backends.faces import CenterFace
            path = registry.resolve("centerface")
            self.faces = CenterFace(path, providers=opts.providers)
            self.models.append(self._model_record("centerface", path))
        if "persons" in opts.backend_list:
            from ..backends.persons import YoloSeg
            path = registry.resolve("yolov5s-seg")
            self.persons = YoloSeg(path, providers=opts.providers)
            self.models.append(self._model_record("yolov5s-seg", path))

    @staticmethod
    def _model_record(name: str, path: Path) -> dict:
        from ..models import registry
        rec = registry.record(name) or {}
        return {"name": name, "file": path.name, "sha256": registry.sha256_of(path), "source": rec.get("source"),
                "licence": registry.spec(name).licence}

    def regions(self, rgb: np.ndarray) -> list[Region]:
        h, w = rgb.shape[:2]
        out: list[Region] = []
        if self.faces:
            for f in self.faces.detect(rgb, self.opts.face_threshold):
                box, mask = face_region(f.box, self.opts.face_grow, w, h)
                out.append(Region("face", box, f.score, "centerface", mask=mask))
        if self.persons:
            for size in self.opts.person_sizes:
                for p in self.persons.detect(rgb, size, self.opts.person_threshold):
                    out.append(Region("person", p.box, p.score, f"yolov5s-seg@{size}", mask=p.mask))
        return out


def face_region(box, grow: float, w: int, h: int) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """A face box grown by `grow`, clipped to the image, and the filled ellipse inside it."""
    import cv2
    x1, y1, x2, y2 = box
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    ax, ay = max(1.0, (x2 - x1) * grow / 2), max(1.0, (y2 - y1) * grow / 2)
    grown = _box_int((cx - ax, cy - ay, cx + ax, cy + ay), w, h)
    gx1, gy1, gx2, gy2 = grown
    mask = np.zeros((max(gy2 - gy1, 0), max(gx2 - gx1, 0)), np.uint8)
    cv2.ellipse(mask, (int(round(cx - gx1)), int(round(cy - gy1))), (int(round(ax)), int(round(ay))), 0, 0, 360, 1, -1)
    return grown, mask > 0


def run_external(command: str, images: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Run the external tool once; read its masks (0 = masked) as bool arrays, True = masked."""
    import shlex

    import cv2
    with tempfile.TemporaryDirectory(prefix="d2p-external-") as tmp:
        out = Path(tmp)
        argv = [a.replace("{input}", str(images)).replace("{output}", str(out)) for a in shlex.split(command)]
        try:
            done = subprocess.run(argv, capture_output=True, text=True, timeout=24 * 3600)
        except FileNotFoundError:
            raise InputError(f"external anonymiser not found: {argv[0]}", hint="install it or fix external_command") from None
        if done.returncode != 0:
            raise StageError(f"external anonymiser failed ({done.returncode}): {done.stderr.strip()[-300:]}")
        masks = {}
        for name in names:
            path = out / f"{Path(name).stem}.png"
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise StageError(f"external anonymiser wrote no mask for {name}", path=path)
            masks[name] = img < 128
        return masks


def anonymise_image(bgr: np.ndarray, detectors: Detectors, opts: AnonymiseOptions, *, points=NO_POINTS,
                    override: dict | None = None, external: np.ndarray | None = None
                    ) -> tuple[np.ndarray, list[Region]]:
    """One image: every detection with its decision, and the final mask (True = masked)."""
    h, w = bgr.shape[:2]
    override = override or {}
    regions = detectors.regions(np.ascontiguousarray(bgr[..., ::-1]))
    if external is not None and external.any():
        regions.append(Region("external", (0, 0, w, h), 1.0, "external", mask=external))
    for box in override.get("mask", []):
        regions.append(Region("forced", _box_int(box, w, h), 1.0, "manifest"))
    decide(regions, points, override, opts, (h, w))
    return final_mask(regions, (h, w), opts), regions


# ---------------------------------------------------------------- the stage


def _originals(scene: SceneDir) -> Path:
    """The undistorted images before masking. Moved aside once; undistort removes the copy when
    it writes new images, so a rerun never masks already-masked pixels."""
    originals = scene.unmasked_images_dir
    if not originals.is_dir():
        if not scene.images_dir.is_dir():
            raise StageError("no undistorted images to anonymise", path=scene.images_dir,
                             hint="run the undistort stage first")
        originals.parent.mkdir(parents=True, exist_ok=True)
        scene.images_dir.rename(originals)
    return originals


def run(scene: SceneDir, opts: AnonymiseOptions) -> StageResult:
    import cv2

    if not opts.enabled:
        record = {"applied": False, "requested": False,
                  "reason": "anonymise: false recorded for this scene (no people in it)"}
        scene.update_meta(anonymisation=record)
        return StageResult("done", {"applied": False})
    from ..io import colmap
    from ..review import write_contact_sheet

    detectors = Detectors(opts)  # fails closed (exit 3) before anything moves when a model is missing
    originals = _originals(scene)
    recon = colmap.read_model(scene.sparse_dir)
    points = colmap.image_points(recon)
    paths = list_images(originals)
    names = [p.name for p in paths]
    unknown = sorted(set(opts.overrides) - set(names))
    if unknown:
        raise InputError(f"anonymise overrides name images the scene does not have: {unknown[:3]}",
                         hint="use the names in images/")
    external = run_external(opts.external_command, originals, names) if "external" in opts.backend_list else {}
    per_image, kept_for_review = [], []
    masked_fraction = []
    with atomic_dir(scene.images_dir) as out_images, atomic_dir(scene.masks_dir) as out_masks:
        for path in progress(paths, desc="anonymise", unit="image"):
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise StageError("cannot read image", path=path)
            h, w = bgr.shape[:2]
            ext = external.get(path.name)
            if ext is not None and ext.shape != (h, w):
                raise StageError(f"external mask is {ext.shape[1]}x{ext.shape[0]}, image {w}x{h}", path=path)
            mask, regions = anonymise_image(bgr, detectors, opts, points=points.get(path.name, NO_POINTS),
                                            override=opts.overrides.get(path.name, {}), external=ext)
            masked_fraction.append(float(mask.mean()))
            cv2.imwrite(str(out_masks / f"{path.stem}.png"), np.where(mask, 0, 255).astype(np.uint8))
            if mask.any():
                encoded = cv2.imencode(path.suffix, apply_fill(bgr, mask, opts),
                                       [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else [])[1]
                (out_images / path.name).write_bytes(encoded.tobytes())
            else:
                shutil.copyfile(path, out_images / path.name)  # untouched pixels keep their bytes
            entry = {"image": path.name, "masked_fraction": round(float(mask.mean()), 5),
                     "regions": [r.record() for r in regions]}
            per_image.append(entry)
            kept_for_review += [{"image": path.name, **r.record()} for r in regions if r.kept]
    scene.report_dir.mkdir(parents=True, exist_ok=True)
    report = {"options": options_to_dict(opts), "models": detectors.models, "images": per_image,
              "kept_for_review": kept_for_review,
              "polarity": "masks/*.png: 0 = masked (person), 255 = kept, as easy-anon"}
    atomic_write_json(scene.anonymise_report_path, json.loads(json.dumps(report, default=list)))
    write_contact_sheet(scene, originals, per_image)
    with_people = sum(1 for e in per_image if e["masked_fraction"] > 0)
    record = {"applied": True, "requested": True, "backends": opts.backend_list, "models": detectors.models,
              "fill": opts.fill, "fill_color": list(opts.fill_color), "images": len(per_image), "images_masked": with_people,
              "kept_for_review": len(kept_for_review), "mask_polarity": "0 = masked, 255 = kept"}
    scene.update_meta(anonymisation=record)
    stats = {"images": len(per_image), "images_masked": with_people,
             "regions": sum(len(e["regions"]) for e in per_image), "kept_for_review": len(kept_for_review),
             "mean_masked_fraction": round(float(np.mean(masked_fraction)) if masked_fraction else 0.0, 5)}
    log.info("anonymise: %d/%d images masked, %d detections kept as static structure (review %s)",
             with_people, len(per_image), len(kept_for_review), scene.contact_sheet_path)
    return StageResult("done", stats)
