"""Which detections are people to mask and which are statues to keep: objects linked across
images by their SfM points, judged once for all their detections; the masks and the fill."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...io.colmap import ImagePoints, ImageProjections
from ...log import get_logger
from .options import AnonymiseOptions

log = get_logger(__name__)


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
        return {
            "kind": self.kind,
            "box": list(self.box),
            "score": round(self.score, 3),
            "model": self.model,
            "sfm_points": self.points,
            "codetected": round(self.codetected, 3),
            "views_ratio": round(self.views_ratio, 2),
            "parallax_ratio": round(self.parallax_ratio, 2),
            "error_px": round(self.error_px, 3),
            "object": self.object,
            "kept": self.kept,
            "rule": self.rule,
        }


def box_int(box, w: int, h: int) -> tuple[int, int, int, int]:
    x1, y1, x2, y2 = box
    return (int(max(0, np.floor(x1))), int(max(0, np.floor(y1))), int(min(w, np.ceil(x2))), int(min(h, np.ceil(y2))))


def inside_any(box, keep_boxes) -> bool:
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return any(k[0] <= cx <= k[2] and k[1] <= cy <= k[3] for k in keep_boxes)


def _observations_inside(region: Region, points: ImagePoints) -> np.ndarray:
    """Bool per observation of the image: inside the region's mask (its box when it has none)."""
    return _xy_inside(region, points.xy)


def _xy_inside(region: Region, xy: np.ndarray) -> np.ndarray:
    """Bool per pixel position: inside the region's mask (its box when it has none)."""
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
    projected: ImageProjections | None = None  # the model's points in this view; None: not registered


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
            good = (
                inside
                & (im.points.views >= opts.statue_min_views)
                & (im.points.error <= _ERROR_FACTOR * scene_error)
                & (im.points.parallax >= opts.statue_min_parallax_ratio * scene_parallax)
            )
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
    candidates = [
        (k, r)
        for k, im in enumerate(images)
        for r in im.regions
        if r.kind == "person" and not r.kept and r.points >= least
    ]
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
    evidence = (
        f"{ids.size} points in {frames} images, {codetected:.0%} of their other views inside detections, "
        f"track length {views:.2f}x and parallax {parallax:.2f}x the scene's"
    )
    if opts.statue_min_points <= 0:
        return False, "masked: the statue rule is off (statue_min_points 0)"
    failed = []
    if ids.size < opts.statue_min_points:
        failed.append(f"fewer than {opts.statue_min_points} points")
    if frames < 2:
        failed.append("seen as a detection in one image only")
    if codetected < opts.statue_min_codetection:
        failed.append(
            f"under {opts.statue_min_codetection:.0%} co-detected (a passer-by's points are the "
            "background, undetected in other views)"
        )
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
            if r.kind not in ("forced", "external") and inside_any(r.box, keep_boxes):
                r.kept, r.rule = "manifest", "kept: inside a manifest keep box"
    _measure(images, opts)
    objects = _objects(images, opts)
    for number, members in enumerate(objects):
        static, rule = _static_object(members, opts)
        for _, r in members:
            r.object, r.rule = number, rule
            r.kept = "static" if static else None
    _confirm_members(images, objects)
    _join_seen_objects(images, objects)
    for im in images:
        _covered_and_faces(im)


def _confirm_members(images: list[SceneImage], objects: list[list[tuple[int, Region]]]) -> None:
    """A detection linked into a static object by shared points is kept only where it is that
    object in its own view by the join rule (_joins: the points the object's other detections
    established project into it, are seen here as this view sees its other points, and their
    silhouette covers it). Shared points alone also link a passer-by standing in front of the
    statue, whose box holds the statue's points around them: with 15 such points in one view of
    the pasted-people orbit (the rule's least), one was kept with the statue. The view's own count
    is evidence, not a gate, both ways. A view without geometry keeps the object's decision."""
    views = {k: _visibility(im) for k, im in enumerate(images) if im.projected is not None and len(im.projected.ids)}
    for members in objects:
        if not members or members[0][1].kept != "static":  # the object's decision, before any member's
            continue
        for k, r in members:
            others = [q.point_ids for j, q in members if j != k]
            if k not in views or not others:
                continue
            if _joins(r, images[k], np.unique(np.concatenate(others)), *views[k]) is None:
                r.kept = None
                r.rule = (
                    f"masked: linked to static object {r.object} by shared points, but not that object here (its "
                    "points from the other views do not project into it as visible as the view's others, or their "
                    "silhouette does not cover it)"
                )


# A detection joins a static object established from the other views (_join_seen_objects) when
# the object's points project into its region here, at least this many of them ...
_JOIN_POINTS = 10
# ... its silhouette here (the hull of those projections) covers this share of the region ...
_JOIN_COVER = 0.7
# ... and the view observes them at at least this share of the rate it observes its other
# points: a visible statue is seen like the rest of the view, one hidden by a passer-by is not.
_JOIN_VISIBLE = 0.5


def _join_seen_objects(images: list[SceneImage], objects: list[list[tuple[int, Region]]]) -> None:
    """A person detection that no object took in (too few points of its own in this view, as in
    a view with few tracks) is the same static object when that object's 3D points, established
    from the other views, project into it here, its silhouette covering the region, and this view
    sees them as it sees its other points (someone standing in front of a statue hides them).
    The view's own count is evidence, not a gate. Without geometry (an unregistered view, an
    object seen in one image only) nothing joins: fail closed."""
    static = [m for m in objects if any(r.kept == "static" for _, r in m) and len({k for k, _ in m}) >= 2]
    if not static:
        return
    object_points = [np.unique(np.concatenate([r.point_ids for _, r in m])) for m in static]
    for k, im in enumerate(images):
        if im.projected is None or not len(im.projected.ids):
            continue
        observed, rate = _visibility(im)
        for r in im.regions:
            if r.kind != "person" or r.kept or r.object is not None:
                continue
            for members, ids in zip(static, object_points):
                if any(j == k for j, _ in members):
                    continue  # the object's own detection here was judged with it
                joined = _joins(r, im, ids, observed, rate)
                if joined:
                    r.object, r.kept, r.rule = members[0][1].object, "static", joined
                    break


def _visibility(im: SceneImage) -> tuple[set, float]:
    """The points a registered view observes, and the share of the model's points projecting
    into it that it observes (what _joins compares a region's rate with)."""
    return set(im.points.ids.tolist()), len(np.unique(im.points.ids)) / max(len(np.unique(im.projected.ids)), 1)


def _joins(r: Region, im: SceneImage, ids: np.ndarray, observed: set, rate: float) -> str | None:
    """The rule's words when region r of image im is the object of points `ids`; else None."""
    import cv2

    proj = im.projected
    mine = np.isin(proj.ids, ids)
    inside = _xy_inside(r, proj.xy) & mine
    count = int(inside.sum())
    if count < _JOIN_POINTS:
        return None
    seen = sum(1 for pid in proj.ids[inside].tolist() if pid in observed)
    if seen < _JOIN_VISIBLE * rate * count:
        return None  # hidden here: someone in front of it
    h, w = im.shape
    hull = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(proj.xy[mine].astype(np.int32)), 1)
    area = np.zeros((h, w), bool)
    _paint(area, r)
    cover = float((area & (hull > 0)).sum()) / max(float(area.sum()), 1.0)
    if cover < _JOIN_COVER:
        return None
    return (
        f"static: the object's {count} points established from the other views project into it, {seen} of them "
        f"observed here (as visible as the view's other points), its silhouette covering {cover:.0%} of it"
    )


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
                if (
                    area.any()
                    and (area & static).sum() >= _COVERED * area.sum()
                    and r.points / float(area.sum()) >= 0.5 * static_density
                ):
                    r.kept, r.rule = (
                        "static",
                        (
                            f"static: {_COVERED:.0%} or more covered by regions kept as "
                            "static, with SfM points as dense as theirs"
                        ),
                    )
    kept_people = [r.box for r in im.regions if r.kind == "person" and r.kept]
    masked_people = [r.box for r in im.regions if r.kind == "person" and not r.kept]
    for r in im.regions:
        if r.kind == "face" and not r.kept:
            if inside_any(r.box, kept_people) and not inside_any(r.box, masked_people):
                r.kept, r.rule = "static", "kept: the face of a kept person"
            elif not r.rule:
                r.rule = "masked: a face" + (" also inside a masked person" if inside_any(r.box, kept_people) else "")
    for r in im.regions:
        if not r.kept and not r.rule:
            r.rule = {"forced": "masked: a manifest mask box", "external": "masked: the external tool's mask"}.get(
                r.kind, "masked: no SfM evidence of static structure"
            )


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
