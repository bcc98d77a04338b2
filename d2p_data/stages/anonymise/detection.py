"""The detectors (CenterFace, YOLOv5s-seg, an external tool) run on one image, with the zoom
pass that looks again, at full resolution, where a small or weak person was found."""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ...backends.faces import CenterFace
from ...backends.persons import YoloSeg
from ...errors import InputError, StageError
from ...io.colmap import ImagePoints
from ...io.hashing import sha256_file
from ...log import get_logger
from ...weights import cache, catalogue
from .options import DETECTOR_MODELS, AnonymiseOptions
from .regions import Region, SceneImage, box_int, decide_scene, final_mask, inside_any

log = get_logger(__name__)


class Detectors:
    """The configured backends, loaded once per run (their weights resolved through weights/cache.py)."""

    def __init__(self, opts: AnonymiseOptions):
        self.opts = opts
        self.faces = self.persons = None
        self.models: list[dict] = []
        if "faces" in opts.backend_list:
            path = cache.resolve(DETECTOR_MODELS["faces"])
            self.faces = CenterFace(path, providers=opts.providers)
            self.models.append(self._model_record(DETECTOR_MODELS["faces"], path))
        if "persons" in opts.backend_list:
            path = cache.resolve(DETECTOR_MODELS["persons"])
            self.persons = YoloSeg(path, providers=opts.providers)
            self.models.append(self._model_record(DETECTOR_MODELS["persons"], path))

    @staticmethod
    def _model_record(name: str, path: Path) -> dict:
        rec = cache.record(name) or {}
        return {
            "name": name,
            "file": path.name,
            "sha256": sha256_file(path),
            "source": rec.get("source"),
            "licence": catalogue.spec(name).licence,
        }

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
        found, weak = self.persons.detect_with_candidates(
            rgb, sizes[0], self.opts.person_threshold, self.opts.person_threshold * WEAK_FRACTION
        )
        out += [Region("person", p.box, p.score, f"yolov5s-seg@{sizes[0]}", mask=p.mask) for p in found]
        zoomed: list[tuple[int, int, int, int]] = []
        for size in sizes[1:]:
            if self.opts.zoom_pass == "full":
                tiles = [(0, 0, w, h)]
            elif self.opts.zoom_pass == "windows":
                tiles = zoom_windows(out, weak, (h, w), sizes[0])
            else:
                tiles = zoom_tiles(out, weak, (h, w), sizes[0], size / sizes[0])
            for x1, y1, x2, y2 in tiles:
                # the tile at the resolution the whole image would have at `size`
                tile_size = max(STRIDE_PX, int(round(size * max(x2 - x1, y2 - y1) / max(h, w) / STRIDE_PX)) * STRIDE_PX)
                for p in self.persons.detect(
                    np.ascontiguousarray(rgb[y1:y2, x1:x2]), tile_size, self.opts.person_threshold
                ):
                    bx1, by1, bx2, by2 = p.box
                    out.append(
                        Region(
                            "person",
                            (bx1 + x1, by1 + y1, bx2 + x1, by2 + y1),
                            p.score,
                            f"yolov5s-seg@{size}",
                            mask=p.mask,
                        )
                    )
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


def zoom_tiles(
    found: list[Region], weak: list[tuple[int, int, int, int]], shape: tuple[int, int], base: int, zoom: float
) -> list[tuple[int, int, int, int]]:
    """The tiles of a zoom x zoom grid (overlapping by TILE_OVERLAP) that hold a reason to look
    closer: a small person of the first pass, a weak candidate of it (under the threshold), or
    a face outside every person it found (someone the person pass missed). An image without
    any costs no second pass at all; neighbouring tiles whose enclosing box costs less than the
    two are that box; tiles that together cost more than the whole image give the whole image."""
    h, w = shape
    spots = [(x, y) for x, y, _ in look_closer(found, weak, shape, base)]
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
    # the tiles overlap: two neighbours of a row or column cost less as the one box around both
    # (their overlap is seen once), and when they would cost more than the whole image, it is
    # cheaper to run that
    tiles = _merged(tiles)
    if sum((x2 - x1) * (y2 - y1) for x1, y1, x2, y2 in tiles) >= w * h:
        return [(0, 0, w, h)]
    return tiles


def look_closer(
    found: list[Region], weak: list[tuple[int, int, int, int]], shape: tuple[int, int], base: int
) -> list[tuple[float, float, float]]:
    """The spots (x, y, the side in image pixels a look around them needs) where the first pass,
    run at `base`, may have missed someone: a person it found small (others like it may stand
    near, unseen), a weak candidate of it (under the threshold), a face outside every person it
    found (someone the person pass missed: the body is about FACE_TO_BODY faces tall)."""
    h, w = shape
    scale = base / max(h, w)  # the first pass's pixels per image pixel
    persons = [r.box for r in found if r.kind == "person"]

    def centre(b):
        return (b[0] + b[2]) / 2, (b[1] + b[3]) / 2

    spots = [(*centre(b), b[3] - b[1]) for b in persons if (b[3] - b[1]) * scale < SMALL_PERSON_PX]
    spots += [(*centre(b), max(b[2] - b[0], b[3] - b[1])) for b in weak]
    spots += [
        (*centre(r.box), FACE_TO_BODY * (r.box[3] - r.box[1]))
        for r in found
        if r.kind == "face" and not inside_any(r.box, persons)
    ]
    return spots


FACE_TO_BODY = 8  # a standing adult is 7-8 heads tall
WINDOW_SIDE = 0.35  # a zoom window's least side, of the image's long side
WINDOW_CONTEXT = 4.0  # a zoom window's side, in spot sizes (a person, a candidate, a body)


def zoom_windows(
    found: list[Region], weak: list[tuple[int, int, int, int]], shape: tuple[int, int], base: int
) -> list[tuple[int, int, int, int]]:
    """Square windows centred on the spots of look_closer, each WINDOW_CONTEXT times its spot's
    size and at least WINDOW_SIDE of the long side (at 1280 for a 640 first pass a 448 px
    input, half of one pass), overlapping windows merged into the box around both where
    that costs less than the two apart; the whole image when the windows cover as much. Much
    less than a tile of the 2 x 2 grid (1.56 passes each) where the spots are few."""
    h, w = shape
    windows = []
    for x, y, size in look_closer(found, weak, shape, base):
        half = max(WINDOW_SIDE * max(h, w), WINDOW_CONTEXT * size) / 2
        windows.append(box_int((x - half, y - half, x + half, y + half), w, h))
    windows = _merged(windows)
    if sum((x2 - x1) * (y2 - y1) for x1, y1, x2, y2 in windows) >= w * h:
        return [(0, 0, w, h)]
    return windows


def _merged(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Boxes with every overlapping pair whose enclosing box is smaller than the two apart
    replaced by it, until none is left; in a fixed order (the spots'), so the same image gives
    the same windows."""

    def area(b):
        return max(b[2] - b[0], 0) * max(b[3] - b[1], 0)

    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                both = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                if area(both) < area(a) + area(b):
                    out[i] = both
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def face_region(box, grow: float, w: int, h: int) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """A face box grown by `grow`, clipped to the image, and the filled ellipse inside it."""
    import cv2

    x1, y1, x2, y2 = box
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    ax, ay = max(1.0, (x2 - x1) * grow / 2), max(1.0, (y2 - y1) * grow / 2)
    grown = box_int((cx - ax, cy - ay, cx + ax, cy + ay), w, h)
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
            raise InputError(
                f"external anonymiser not found: {argv[0]}", hint="install it or fix external_command"
            ) from None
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


def detect_image(
    bgr: np.ndarray, detectors: Detectors, *, override: dict | None = None, external: np.ndarray | None = None
) -> list[Region]:
    """Every region of one image: detections, the external tool's mask, manifest mask boxes."""
    h, w = bgr.shape[:2]
    override = override or {}
    regions = detectors.regions(np.ascontiguousarray(bgr[..., ::-1]))
    if external is not None and external.any():
        regions.append(Region("external", (0, 0, w, h), 1.0, "external", mask=external))
    for box in override.get("mask", []):
        regions.append(Region("forced", box_int(box, w, h), 1.0, "manifest"))
    return regions


def anonymise_image(
    bgr: np.ndarray,
    detectors: Detectors,
    opts: AnonymiseOptions,
    *,
    override: dict | None = None,
    external: np.ndarray | None = None,
) -> tuple[np.ndarray, list[Region]]:
    """One image on its own: every detection with its decision, and the final mask (True =
    masked). Without other views there is no evidence of static structure: every detection
    outside a manifest keep box is masked (fail closed)."""
    h, w = bgr.shape[:2]
    regions = detect_image(bgr, detectors, override=override, external=external)
    decide_scene([SceneImage("image", regions, ImagePoints.empty(), override or {}, (h, w))], opts)
    return final_mask(regions, (h, w), opts), regions
