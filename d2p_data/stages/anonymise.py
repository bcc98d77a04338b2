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
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..backends import faces as face_backend, persons as person_backend
from ..errors import InputError, StageError
from ..io.colmap import ImagePoints
from ..io.fsutil import atomic_dir, atomic_write_json
from ..io.hashing import sha256_file
from ..io.images import list_images
from ..log import get_logger, progress
from ..options import options_to_dict
from ..scene import SceneDir
from .base import StageResult

log = get_logger(__name__)
VERSION = 3
BACKENDS = ("faces", "persons", "external")
# The model file each detector backend loads (the registry's names).
DETECTOR_MODELS = {"faces": face_backend.MODEL, "persons": person_backend.MODEL}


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
    face_max_size: int = 640
    """CenterFace sees the whole image at most this long side (px; 0: full resolution); the zoom pass's regions it sees at full resolution, so small faces in crowds are still found."""
    person_threshold: float = 0.25
    """YOLO person score threshold (objectness x p(person))."""
    person_sizes: tuple[int, ...] = (640, 1280)
    """Inference sizes (long side, px) whose person masks are united: small sizes catch close people, large ones distant people."""
    zoom_pass: Literal["tiles", "full"] = "tiles"
    """tiles: the larger person_sizes (and full-resolution faces) look only at the tiles where the smallest found a small person, a weak candidate or a face without a body, or at the whole image when those tiles would cost more; full: always the whole image."""
    dilate: float = 0.005
    """Grow the final mask by this fraction of the image's long side."""
    fill: Literal["solid", "blur", "average_border"] = "solid"
    """How masked pixels are replaced: solid colour (as D2P), Gaussian blur (kernel = long side / 10), or each region's border colour."""
    fill_color: tuple[int, ...] = (0, 0, 0)
    """RGB colour of the solid fill."""
    statue_min_points: int = 15
    """An object (a person detection and its detections in other images, linked by shared SfM points) with at least this many well-observed points can be static structure (a statue); 0 masks every detection."""
    statue_min_views: int = 4
    """SfM points count for the statue rule only when seen in at least this many images."""
    statue_min_codetection: float = 0.5
    """... at least this share of those points' views in other images lie inside a detection there (a statue: about 1; a passer-by's background: about 0) ..."""
    statue_min_track_ratio: float = 0.5
    """... the points' median track length is at least this times the scene's ..."""
    statue_min_parallax_ratio: float = 0.5
    """... and their median parallax (widest angle between viewing rays) at least this times the scene's (a companion moving with the camera: about 0)."""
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


def check_models(opts: AnonymiseOptions) -> None:
    """The detectors' model files are present (checked before any stage of a run starts)."""
    from ..weights import cache
    if not opts.enabled:
        return
    cache.require(model for backend, model in DETECTOR_MODELS.items() if backend in opts.backend_list)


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
    points: int = 0  # SfM points inside its mask seen in >= statue_min_views images
    codetected: float = 0.0  # share of those points' views in other images that lie inside a detection there
    views_ratio: float = 0.0  # median track length inside / the scene's
    parallax_ratio: float = 0.0  # median parallax inside / the scene's
    error_px: float = 0.0  # median reprojection error of the points inside
    object: int | None = None  # the object (across images) it belongs to
    kept: str | None = None  # why it stays unmasked: "static" (SfM) or "manifest"
    rule: str = ""  # the rule that decided, in words
    mask: np.ndarray | None = field(default=None, repr=False)  # bool, the box's region
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)

    def record(self) -> dict:
        return {"kind": self.kind, "box": list(self.box), "score": round(self.score, 3), "model": self.model,
                "sfm_points": self.points, "codetected": round(self.codetected, 3),
                "views_ratio": round(self.views_ratio, 2), "parallax_ratio": round(self.parallax_ratio, 2),
                "error_px": round(self.error_px, 3), "object": self.object, "kept": self.kept, "rule": self.rule}


def _box_int(box, w: int, h: int) -> tuple[int, int, int, int]:
    x1, y1, x2, y2 = box
    return (int(max(0, np.floor(x1))), int(max(0, np.floor(y1))), int(min(w, np.ceil(x2))), int(min(h, np.ceil(y2))))


def _inside(box, keep_boxes) -> bool:
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return any(k[0] <= cx <= k[2] and k[1] <= cy <= k[3] for k in keep_boxes)


def _observations_inside(region: Region, points: ImagePoints) -> np.ndarray:
    """Bool per observation of the image: inside the region's mask (its box when it has none)."""
    xy = points.xy
    if len(xy) == 0:
        return np.zeros(0, bool)
    x1, y1, x2, y2 = region.box
    ix, iy = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    inside = (ix >= x1) & (ix < x2) & (iy >= y1) & (iy < y2)
    if region.mask is not None:
        sel = np.flatnonzero(inside)
        inside[sel] = region.mask[iy[sel] - y1, ix[sel] - x1]
    return inside


@dataclass
class SceneImage:
    """One image as the statue rule sees it: its detections, its SfM observations, its overrides."""

    name: str
    regions: list[Region]
    points: ImagePoints
    override: dict
    shape: tuple[int, int]


# Detection kinds that say "a person is here" in an image (the co-detection evidence).
_DETECTIONS = ("person", "face", "external")
# Two detections in different images are one object when they share this many of their points
# (and at least this share of the smaller set).
_LINK_POINTS, _LINK_SHARE = 3, 0.2
# A person detection this much covered by regions kept as static in its image is kept with them.
_COVERED = 0.7
# A point counts for the statue rule only with a reprojection error within this factor of the
# scene's median.
_ERROR_FACTOR = 2.0


def _measure(images: list[SceneImage], opts: AnonymiseOptions) -> None:
    """Each candidate region's evidence: its good SfM points, how often those points are inside
    a detection in the other images that see them, their track lengths, parallax and errors
    against the scene's."""
    every_views = np.concatenate([im.points.views for im in images]) if images else np.zeros(0)
    every_parallax = np.concatenate([im.points.parallax for im in images]) if images else np.zeros(0)
    every_error = np.concatenate([im.points.error for im in images]) if images else np.zeros(0)
    scene_views = max(float(np.median(every_views)), 1.0) if every_views.size else 1.0
    scene_parallax = max(float(np.median(every_parallax)), 1e-6) if every_parallax.size else 1e-6
    scene_error = max(float(np.median(every_error)), 1e-6) if every_error.size else 1e-6
    # point id -> [views in any image, of which inside a detection]
    seen: dict[int, list[int]] = {}
    for im in images:
        detected = np.zeros(len(im.points.ids), bool)
        for r in im.regions:
            if r.kind in _DETECTIONS:
                detected |= _observations_inside(r, im.points)
        for pid, hit in zip(im.points.ids.tolist(), detected.tolist()):
            entry = seen.setdefault(pid, [0, 0])
            entry[0] += 1
            entry[1] += hit
    for im in images:
        for r in im.regions:
            if r.kind not in ("person", "face"):
                continue
            inside = _observations_inside(r, im.points)
            # The points that look like static structure one by one: seen often enough, fitting
            # the static model like the scene's points do, with parallax. Features on someone
            # moving slowly can still be triangulated, but fit badly (pasted walkers in the
            # test scene: 1.3-1.5 px median error against the statue's 0.5-0.6 px).
            good = (inside & (im.points.views >= opts.statue_min_views)
                    & (im.points.error <= _ERROR_FACTOR * scene_error)
                    & (im.points.parallax >= opts.statue_min_parallax_ratio * scene_parallax))
            r.point_ids = np.unique(im.points.ids[good])
            r.points = int(r.point_ids.size)
            if inside.any():
                r.views_ratio = float(np.median(im.points.views[inside]) / scene_views)
                r.parallax_ratio = float(np.median(im.points.parallax[inside]) / scene_parallax)
                r.error_px = float(np.median(im.points.error[inside]))
            # The views of these points in the other images (this image's own view left out).
            others = sum(seen[p][0] - 1 for p in r.point_ids.tolist())
            hits = sum(seen[p][1] - 1 for p in r.point_ids.tolist())  # this view is inside r itself
            r.codetected = hits / others if others else 0.0


def _objects(images: list[SceneImage], opts: AnonymiseOptions) -> list[list[tuple[int, Region]]]:
    """Person detections of different images that share SfM points, grouped (union-find).
    Only a detection with enough points of its own takes part: a few statue points at the
    edge of a passer-by's mask must not make the passer-by part of the statue."""
    least = max(1, opts.statue_min_points)
    candidates = [(k, r) for k, im in enumerate(images) for r in im.regions
                  if r.kind == "person" and not r.kept and r.points >= least]
    parent = list(range(len(candidates)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    by_point: dict[int, list[int]] = {}
    for i, (_, r) in enumerate(candidates):
        for pid in r.point_ids.tolist():
            by_point.setdefault(pid, []).append(i)
    shared: dict[tuple[int, int], int] = {}
    for members in by_point.values():
        for a in members:
            for b in members:
                if a < b and candidates[a][0] != candidates[b][0]:
                    shared[(a, b)] = shared.get((a, b), 0) + 1
    for (a, b), count in sorted(shared.items()):
        smaller = min(candidates[a][1].points, candidates[b][1].points)
        if count >= max(_LINK_POINTS, _LINK_SHARE * smaller):
            parent[root(a)] = root(b)
    groups: dict[int, list[tuple[int, Region]]] = {}
    for i, item in enumerate(candidates):
        groups.setdefault(root(i), []).append(item)
    return sorted(groups.values(), key=lambda g: (g[0][0], g[0][1].box))


def _static_object(members: list[tuple[int, Region]], opts: AnonymiseOptions) -> tuple[bool, str]:
    """The rule, on the pooled evidence of one object's detections."""
    ids = np.unique(np.concatenate([r.point_ids for _, r in members]))
    weight = np.array([r.points for _, r in members], float)
    codetected = float(np.average([r.codetected for _, r in members], weights=weight))
    views = float(np.average([r.views_ratio for _, r in members], weights=weight))
    parallax = float(np.average([r.parallax_ratio for _, r in members], weights=weight))
    frames = len({k for k, _ in members})
    evidence = (f"{ids.size} points in {frames} images, {codetected:.0%} of their other views inside detections, "
                f"track length {views:.2f}x and parallax {parallax:.2f}x the scene's")
    if opts.statue_min_points <= 0:
        return False, "masked: the statue rule is off (statue_min_points 0)"
    failed = []
    if ids.size < opts.statue_min_points:
        failed.append(f"fewer than {opts.statue_min_points} points")
    if frames < 2:
        failed.append("seen as a detection in one image only")
    if codetected < opts.statue_min_codetection:
        failed.append(f"under {opts.statue_min_codetection:.0%} co-detected (a passer-by's points are the "
                      "background, undetected in other views)")
    if views < opts.statue_min_track_ratio:
        failed.append(f"tracks under {opts.statue_min_track_ratio:g}x the scene's")
    if parallax < opts.statue_min_parallax_ratio:
        failed.append(f"parallax under {opts.statue_min_parallax_ratio:g}x the scene's (moves with the camera)")
    if failed:
        return False, f"masked: {evidence}; " + ", ".join(failed)
    return True, f"static: {evidence}"


def decide_scene(images: list[SceneImage], opts: AnonymiseOptions) -> None:
    """Mark the regions of every image that stay unmasked, with the rule that decided.

    Manifest keep boxes first. Then a person detection is static structure (a statue) when
    the object it belongs to (its detections in all images, linked by shared SfM points) has
    enough well-observed points, seen as a detection in several images, whose views in the
    other images lie inside detections there (a statue is detected in every view; the points
    inside a passer-by's box are the background behind them, undetected elsewhere), with
    tracks and parallax like the scene's (a companion moving with the camera has none). The
    decision is the object's: every detection of one statue gets the same. A detection mostly
    covered by regions kept as static in its image is kept with them; a face inside a kept
    person is kept unless a masked person holds it too. Everything else is masked."""
    for im in images:
        keep_boxes = im.override.get("keep", [])
        for r in im.regions:
            if r.kind not in ("forced", "external") and _inside(r.box, keep_boxes):
                r.kept, r.rule = "manifest", "kept: inside a manifest keep box"
    _measure(images, opts)
    for number, members in enumerate(_objects(images, opts)):
        static, rule = _static_object(members, opts)
        for _, r in members:
            r.object, r.rule = number, rule
            r.kept = "static" if static else None
    for im in images:
        _covered_and_faces(im)


def _covered_and_faces(im: SceneImage) -> None:
    h, w = im.shape
    static = np.zeros((h, w), bool)
    kept = [r for r in im.regions if r.kept == "static" and r.kind == "person"]
    for r in kept:
        _paint(static, r)
    if static.any():
        # good points per pixel of the kept regions (overlaps counted once is close enough)
        static_density = sum(r.points for r in kept) / float(static.sum())
        for r in im.regions:
            if r.kind == "person" and not r.kept:
                area = np.zeros((h, w), bool)
                _paint(area, r)
                # Covered, and showing the kept structure itself: someone in front of a statue
                # hides its points, and their own pixels carry (almost) no static-like points.
                if (area.any() and (area & static).sum() >= _COVERED * area.sum()
                        and r.points / float(area.sum()) >= 0.5 * static_density):
                    r.kept, r.rule = "static", (f"static: {_COVERED:.0%} or more covered by regions kept as "
                                                "static, with SfM points as dense as theirs")
    kept_people = [r.box for r in im.regions if r.kind == "person" and r.kept]
    masked_people = [r.box for r in im.regions if r.kind == "person" and not r.kept]
    for r in im.regions:
        if r.kind == "face" and not r.kept:
            if _inside(r.box, kept_people) and not _inside(r.box, masked_people):
                r.kept, r.rule = "static", "kept: the face of a kept person"
            elif not r.rule:
                r.rule = "masked: a face" + (" also inside a masked person" if _inside(r.box, kept_people) else "")
    for r in im.regions:
        if not r.kept and not r.rule:
            r.rule = {"forced": "masked: a manifest mask box", "external": "masked: the external tool's mask"}.get(
                r.kind, "masked: no SfM evidence of static structure")


def _paint(canvas: np.ndarray, r: Region) -> None:
    x1, y1, x2, y2 = r.box
    if r.mask is None:
        canvas[y1:y2, x1:x2] = True
    else:
        canvas[y1:y2, x1:x2] |= r.mask


def final_mask(regions: list[Region], shape: tuple[int, int], opts: AnonymiseOptions) -> np.ndarray:
    """True where pixels are masked: every region not kept, dilated."""
    import cv2
    h, w = shape
    mask = np.zeros(shape, bool)
    for r in regions:
        if not r.kept:
            _paint(mask, r)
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
    """The configured backends, loaded once per run (their weights resolved through weights/cache.py)."""

    def __init__(self, opts: AnonymiseOptions):
        from ..weights import cache
        self.opts = opts
        self.faces = self.persons = None
        self.models: list[dict] = []
        if "faces" in opts.backend_list:
            from ..backends.faces import CenterFace
            path = cache.resolve(DETECTOR_MODELS["faces"])
            self.faces = CenterFace(path, providers=opts.providers)
            self.models.append(self._model_record(DETECTOR_MODELS["faces"], path))
        if "persons" in opts.backend_list:
            from ..backends.persons import YoloSeg
            path = cache.resolve(DETECTOR_MODELS["persons"])
            self.persons = YoloSeg(path, providers=opts.providers)
            self.models.append(self._model_record(DETECTOR_MODELS["persons"], path))

    @staticmethod
    def _model_record(name: str, path: Path) -> dict:
        from ..weights import cache, catalogue
        rec = cache.record(name) or {}
        return {"name": name, "file": path.name, "sha256": sha256_file(path), "source": rec.get("source"),
                "licence": catalogue.spec(name).licence}

    def regions(self, rgb: np.ndarray) -> list[Region]:
        """Two passes. The first sees the whole image at the smallest of person_sizes, and
        faces at face_max_size: near people, and the spots where it may have missed someone
        (small persons, weak candidates, faces without a body). The zoom pass then looks at
        those spots only (zoom_tiles), at each larger person size and with faces at full
        resolution: a tile of 1/z of the image run at the small size sees at z times the
        resolution, as the whole image at the larger size would, for the cost of one tile.
        An image without such spots costs one pass of each detector at the small scale."""
        h, w = rgb.shape[:2]
        out: list[Region] = []
        face_scale = min(1.0, self.opts.face_max_size / max(h, w)) if self.opts.face_max_size else 1.0
        if self.faces:
            out += self._faces(rgb, (0, 0), face_scale, (h, w))
        if not self.persons:
            return out
        sizes = sorted(self.opts.person_sizes)
        # One pass also yields the weak candidates (a fifth of the threshold): where the small
        # size half sees someone, the larger one looks (NMS keeps every strong box first).
        found, weak = self.persons.detect_with_candidates(rgb, sizes[0], self.opts.person_threshold,
                                                          self.opts.person_threshold * WEAK_FRACTION)
        out += [Region("person", p.box, p.score, f"yolov5s-seg@{sizes[0]}", mask=p.mask) for p in found]
        zoomed: list[tuple[int, int, int, int]] = []
        for size in sizes[1:]:
            if self.opts.zoom_pass == "full":
                tiles = [(0, 0, w, h)]
            else:
                tiles = zoom_tiles(out, weak, (h, w), sizes[0], size / sizes[0])
            for x1, y1, x2, y2 in tiles:
                # the tile at the resolution the whole image would have at `size`
                tile_size = max(STRIDE_PX, int(round(size * max(x2 - x1, y2 - y1) / max(h, w) / STRIDE_PX)) * STRIDE_PX)
                for p in self.persons.detect(np.ascontiguousarray(rgb[y1:y2, x1:x2]), tile_size,
                                             self.opts.person_threshold):
                    bx1, by1, bx2, by2 = p.box
                    out.append(Region("person", (bx1 + x1, by1 + y1, bx2 + x1, by2 + y1), p.score,
                                      f"yolov5s-seg@{size}", mask=p.mask))
            zoomed += [t for t in tiles if t not in zoomed]
        if self.faces and face_scale < 1.0:
            for x1, y1, x2, y2 in zoomed:
                out += self._faces(np.ascontiguousarray(rgb[y1:y2, x1:x2]), (x1, y1), 1.0, (h, w))
        return out

    def _faces(self, rgb: np.ndarray, origin: tuple[int, int], scale: float, shape: tuple[int, int]) -> list[Region]:
        """CenterFace on an image or a tile of it (at `origin`) seen at `scale`, as face regions
        in the pixels of the whole image (`shape`)."""
        h, w = shape
        ox, oy = origin
        model = "centerface" if scale >= 1.0 else f"centerface@{round(scale * max(h, w))}"
        out = []
        for f in self.faces.detect(rgb, self.opts.face_threshold, scale=scale):
            x1, y1, x2, y2 = f.box
            box, mask = face_region((x1 + ox, y1 + oy, x2 + ox, y2 + oy), self.opts.face_grow, w, h)
            out.append(Region("face", box, f.score, model, mask=mask))
        return out


# A person the small pass finds at under this height (its own pixels) is near the limit of what
# it can see: others like it may be missed, so the larger size looks around it.
SMALL_PERSON_PX = 48
WEAK_FRACTION = 0.2
TILE_OVERLAP = 0.25
STRIDE_PX = 32  # YOLO input sizes are multiples of its stride


def zoom_tiles(found: list[Region], weak: list[tuple[int, int, int, int]], shape: tuple[int, int], base: int,
               zoom: float) -> list[tuple[int, int, int, int]]:
    """The tiles of a zoom x zoom grid (overlapping by TILE_OVERLAP) that hold a reason to look
    closer: a small person of the first pass, a weak candidate of it (under the threshold), or
    a face outside every person it found (someone the person pass missed). An image without
    any costs no second pass at all; tiles that together cost more than the whole image give
    the whole image."""
    h, w = shape
    scale = base / max(h, w)  # the first pass's pixels per image pixel
    persons = [r.box for r in found if r.kind == "person"]
    spots = [((b[0] + b[2]) / 2, (b[1] + b[3]) / 2) for b in persons if (b[3] - b[1]) * scale < SMALL_PERSON_PX]
    spots += [((b[0] + b[2]) / 2, (b[1] + b[3]) / 2) for b in weak]
    spots += [((r.box[0] + r.box[2]) / 2, (r.box[1] + r.box[3]) / 2) for r in found
              if r.kind == "face" and not _inside(r.box, persons)]
    if not spots or zoom <= 1:
        return []
    count = int(np.ceil(zoom))
    tw, th = int(np.ceil(w / zoom)), int(np.ceil(h / zoom))
    tiles: list[tuple[int, int, int, int]] = []
    for gy in range(count):
        for gx in range(count):
            x1 = int(round(gx * (w - tw) / max(count - 1, 1)))
            y1 = int(round(gy * (h - th) / max(count - 1, 1)))
            x1, y1 = max(0, x1 - int(TILE_OVERLAP * tw / 2)), max(0, y1 - int(TILE_OVERLAP * th / 2))
            x2 = min(w, x1 + int(tw * (1 + TILE_OVERLAP)))
            y2 = min(h, y1 + int(th * (1 + TILE_OVERLAP)))
            if any(x1 <= x < x2 and y1 <= y < y2 for x, y in spots):
                tiles.append((x1, y1, x2, y2))
    # the tiles overlap: when they would cost more than the whole image, it is cheaper to run that
    if sum((x2 - x1) * (y2 - y1) for x1, y1, x2, y2 in tiles) >= w * h:
        return [(0, 0, w, h)]
    return tiles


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


def detect_image(bgr: np.ndarray, detectors: Detectors, *, override: dict | None = None,
                 external: np.ndarray | None = None) -> list[Region]:
    """Every region of one image: detections, the external tool's mask, manifest mask boxes."""
    h, w = bgr.shape[:2]
    override = override or {}
    regions = detectors.regions(np.ascontiguousarray(bgr[..., ::-1]))
    if external is not None and external.any():
        regions.append(Region("external", (0, 0, w, h), 1.0, "external", mask=external))
    for box in override.get("mask", []):
        regions.append(Region("forced", _box_int(box, w, h), 1.0, "manifest"))
    return regions


def anonymise_image(bgr: np.ndarray, detectors: Detectors, opts: AnonymiseOptions, *,
                    override: dict | None = None, external: np.ndarray | None = None
                    ) -> tuple[np.ndarray, list[Region]]:
    """One image on its own: every detection with its decision, and the final mask (True =
    masked). Without other views there is no evidence of static structure: every detection
    outside a manifest keep box is masked (fail closed)."""
    h, w = bgr.shape[:2]
    regions = detect_image(bgr, detectors, override=override, external=external)
    decide_scene([SceneImage("image", regions, ImagePoints.empty(), override or {}, (h, w))], opts)
    return final_mask(regions, (h, w), opts), regions


# ---------------------------------------------------------------- the stage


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
    # Detect in every image first: the statue rule decides per object, across the images.
    images = []
    for path in progress(paths, desc="anonymise: detect", unit="image"):
        bgr = _read(path)
        h, w = bgr.shape[:2]
        ext = external.get(path.name)
        if ext is not None and ext.shape != (h, w):
            raise StageError(f"external mask is {ext.shape[1]}x{ext.shape[0]}, image {w}x{h}", path=path)
        override = opts.overrides.get(path.name, {})
        images.append(SceneImage(path.name, detect_image(bgr, detectors, override=override, external=ext),
                                 points.get(path.name, ImagePoints.empty()), override, (h, w)))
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
