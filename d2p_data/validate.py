"""Check a scene, a packaged scene or a whole dataset against every rule, from the data itself.

Nothing recorded is trusted where it can be recomputed: the reprojection error, the pair
overlaps, the camera models, the image set and the hashes are all computed again here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import protocol
from .errors import D2PError, InputError
from .io import colmap, pair_lists
from .io.hashing import sha256_file
from .io.fsutil import is_regular_file, private_temp_dir
from .io.images import decoded_size, list_images, published_image_problems
from .io.package import parse_manifest, safe_unpack
from .names import case_collisions, is_safe
from .scene import read_json_file
from .protocol import MANIFEST_FILE, PublishedLayout, anonymisation_record


@dataclass
class Check:
    name: str
    passed: bool
    detail: str


@dataclass
class SceneReport:
    path: str
    kind: str  # scene folder | tarball
    checks: list[Check] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    def add(self, name: str, passed: bool, detail: str) -> None:
        self.checks.append(Check(name, bool(passed), detail))

    def as_dict(self) -> dict:
        return {"path": self.path, "kind": self.kind, "passed": self.passed,
                "checks": [asdict(c) for c in self.checks]}


def _check_anonymisation(report: SceneReport, root: PublishedLayout, meta: dict, image_names: set[str]) -> None:
    record = anonymisation_record(meta)
    if record.get("applied"):
        masks = {p.name for p in list_images(root.masks_dir)} if root.masks_dir.is_dir() else set()
        missing = sorted(n for n in image_names if protocol.mask_name(n) not in masks)
        report.add("anonymisation", not missing,
                   f"masks for all {len(image_names)} images" if not missing else f"no mask for {missing[:3]}")
        if not missing:
            _check_masks_applied(report, root, record, image_names)
    elif record.get("requested") is False and record.get("reason"):
        report.add("anonymisation", True, f"not anonymised by decision: {record['reason']}")
    else:
        report.add("anonymisation", False, "the scene was not anonymised (set anonymise: false only for "
                   "scenes without people)")


# JPEG ringing reaches a few pixels into a solid fill; compare only well inside each mask.
_MASK_ERODE_PX = 3
_MAX_FILL_DEVIATION = 20.0


def _check_masks_applied(report: SceneReport, root: PublishedLayout, record: dict, image_names: set[str]) -> None:
    """Masks match their images in size and, for a solid fill, the masked pixels hold the fill colour."""
    import cv2
    colour = record.get("fill_color")
    bad_size, unfilled = [], []
    kernel = np.ones((2 * _MASK_ERODE_PX + 1,) * 2, np.uint8)
    for name in sorted(image_names):
        mask = cv2.imread(str(root.mask_path(name)), cv2.IMREAD_GRAYSCALE)
        image = cv2.imread(str(root.images_dir / name), cv2.IMREAD_COLOR)
        if mask is None or image is None or mask.shape != image.shape[:2]:
            bad_size.append(name)
            continue
        if record.get("fill") == "solid" and colour is not None:
            inner = cv2.erode((mask < 128).astype(np.uint8), kernel) > 0
            if inner.any():
                deviation = float(np.abs(image[inner].astype(np.float64) - np.array(colour[::-1])).mean())
                if deviation > _MAX_FILL_DEVIATION:
                    unfilled.append(f"{name} ({deviation:.0f} from the fill colour)")
    if bad_size:
        report.add("masks_applied", False, f"masks missing, unreadable or of another size than the image: {bad_size[:3]}")
    elif unfilled:
        report.add("masks_applied", False, f"masked pixels are not filled in {unfilled[:3]}")
    else:
        what = "masked pixels hold the fill colour" if record.get("fill") == "solid" else f"{record.get('fill')} fill"
        report.add("masks_applied", True, f"masks match their images; {what}")


def validate_scene_root(folder: Path, report: SceneReport, *, packaged: bool, deep: bool = False) -> None:
    """Every rule on a folder holding scene.json, images/, sparse/, pairs.txt (and a manifest if
    packaged). deep: also recompute what is costly to (each pair's error bar, from the model)."""
    root = PublishedLayout(Path(folder))
    if packaged:
        _check_manifest(root, report)
        _check_members(root, report)
    try:
        meta = read_json_file(root.scene_json_path, protocol.SCENE_FILE)
    except InputError as exc:
        report.add("scene_json", False, exc.message)
        return
    problems = protocol.scene_json_problems(meta, packaged=packaged, folder_name=Path(folder).name,
                                            is_safe_name=is_safe)
    if not packaged and isinstance(meta, dict) and not problems and "options" not in meta:
        problems = ["options is missing"]
    report.add("scene_json", not problems, ("all fields present and of their types" if packaged
                                            else "working scene.json") if not problems else "; ".join(problems[:3]))
    if problems:
        return  # the checks below read its records
    try:
        recon = colmap.read_model(root.sparse_dir)
    except (D2PError, ValueError) as exc:
        report.add("model", False, f"no readable model in sparse/ ({exc})")
        return
    cameras = colmap.camera_summaries(recon)
    bad = [c["camera_id"] for c in cameras if c["model"] != "PINHOLE"]
    report.add("cameras_pinhole", not bad, f"{len(cameras)} PINHOLE cameras" if not bad else
               f"cameras {bad} are not PINHOLE")
    _check_cameras_plausible(report, recon, meta)
    in_model = {recon.image(i).name for i in recon.reg_image_ids()}
    all_images = {img.name for img in recon.images.values()}
    on_disk = {p.relative_to(root.images_dir).as_posix() for p in list_images(root.images_dir)} \
        if root.images_dir.is_dir() else set()
    unregistered = sorted(all_images - in_model)
    missing, extra = sorted(in_model - on_disk), sorted(on_disk - in_model)
    _check_images_decode(report, root, recon)
    unsafe = sorted(n for n in all_images if not is_safe(n))
    clashes = case_collisions(all_images | on_disk)
    report.add("image_names", not (unsafe or clashes),
               f"{len(all_images)} names in the safe alphabet (d2p_data/names.py), distinct in any case"
               if not (unsafe or clashes) else f"names outside the safe alphabet: {unsafe[:3]}" if unsafe
               else f"names that differ only in case (one file on a case-insensitive disk): {clashes[:3]}")
    report.add("images_registered", not (missing or extra or unregistered),
               f"{len(in_model)} images, all registered and present" if not (missing or extra or unregistered)
               else f"missing files {missing[:3]}, files not in the model {extra[:3]}, unregistered {unregistered[:3]}")
    error = protocol.reprojection_check(colmap.reprojection_errors(recon, undistorted=True))
    report.add("reprojection_error", error.passed, error.describe())
    _check_pairs(root, recon, report, meta, deep)
    _check_anonymisation(report, root, meta, in_model)
    files = [p for folder in (root.images_dir, root.masks_dir) if folder.is_dir() for p in list_images(folder)]
    problems = {p.relative_to(root.root).as_posix(): published_image_problems(p.read_bytes(), p.name) for p in files}
    dirty = {k: v for k, v in problems.items() if v}
    report.add("image_metadata", not dirty, f"{len(problems)} images and masks of the format their names say, "
               "without metadata or trailing bytes" if not dirty
               else f"{len(dirty)} files carry what a published image must not, e.g. {next(iter(dirty.items()))}")


def _check_cameras_plausible(report: SceneReport, recon, meta: dict) -> None:
    """d2p_data/cameras.py's rule, again, on the distorted cameras recorded by the gate, and
    the published PINHOLE cameras must be what undistortion makes of them."""
    from . import cameras as camera_rule

    recorded = {c.get("camera_id"): c for c in (meta.get("gate") or {}).get("cameras") or []}
    published = {c["camera_id"]: c for c in colmap.camera_summaries(recon)}
    problems = []
    for cid in colmap.cameras_in_use(recon):
        record = recorded.get(cid)
        if record is None:
            problems.append(f"camera {cid}: scene.json records no source camera (gate.cameras)")
            continue
        absurd = camera_rule.record_problem(record, (published[cid]["width"], published[cid]["height"]))
        if absurd:
            problems.append(absurd)
            continue
        try:
            check = camera_rule.check_recorded(record)
        except (ValueError, KeyError, TypeError) as exc:
            problems.append(f"camera {cid}: unreadable source camera record ({exc})")
            continue
        if not check.plausible:
            problems.append(check.reason())
        size, expected = (published[cid]["width"], published[cid]["height"]), check.undistorted_size
        if size != expected:
            problems.append(f"camera {cid}: published {size[0]}x{size[1]}, but undistorting its source camera "
                            f"gives {expected[0]}x{expected[1]}")
    report.add("cameras_plausible", not problems,
               f"{len(recorded)} source cameras invertible over the image, undistorted within "
               f"{camera_rule.MIN_AREA_RATIO:g}-{camera_rule.MAX_AREA_RATIO:g}x of their size"
               if not problems else "; ".join(problems[:3]))


def _check_pairs(root: PublishedLayout, recon, report: SceneReport, meta: dict, deep: bool) -> None:
    """Every listed pair, recomputed from the model, meets the pair rule the scene was built
    with (never looser than the protocol's)."""
    if not root.pairs_path.is_file():
        report.add("pairs_overlap", False, f"no {protocol.PAIRS_FILE}")
        return
    min_overlap, min_cov = protocol.recorded_pair_rule(meta)
    try:
        pairs = pair_lists.read_pairs(root.pairs_path)
    except InputError as exc:
        report.add("pairs_overlap", False, exc.message)
        return
    obs = colmap.observations(recon)
    index = {n: k for k, n in enumerate(obs.names)}
    unknown = [p for p in pairs if p[0] not in index or p[1] not in index]
    if unknown or not pairs:
        report.add("pairs_overlap", False, f"pairs naming images not in the model: {unknown[:3]}" if unknown
                   else f"{protocol.PAIRS_FILE} lists no pair")
        return
    repeated = pair_lists.repeated_pairs(pairs)
    if repeated:
        report.add("pairs_overlap", False, f"pairs listed twice or pairing an image with itself: {repeated[:3]}")
        return
    table = protocol.covisibility(obs).lookup()
    failing = []
    worst = 1.0
    measured = {}
    for a, b in pairs:
        c, o = table.get(tuple(sorted((index[a], index[b]))), (0, 0.0))
        measured[(a, b)] = (c, o)
        worst = min(worst, o)
        if not protocol.pair_passes(c, o, min_overlap, min_cov):
            failing.append(f"{a} {b} ({c} points, {o:.3f})")
    report.add("pairs_overlap", not failing,
               f"{len(pairs)} pairs, lowest overlap {worst:.3f} (>= {min_overlap:g}, >= {min_cov} points)"
               if not failing else f"{len(failing)} pairs below the rule: {failing[:3]}")
    rows = _check_pairs_record(root, report, measured, len(pairs))
    if deep and rows is not None:
        _check_pair_sigmas(recon, report, rows)


def _check_pair_sigmas(recon, report: SceneReport, rows: list[dict]) -> None:
    """validate --deep: every pair's error bar, recomputed from the model, is the one published."""
    pairs = [(r["image1"], r["image2"]) for r in rows]
    try:
        sigmas = colmap.published_pair_sigmas(recon, pairs).pairs
    except D2PError as exc:
        report.add("pair_sigmas", False, f"could not be recomputed: {exc.message}")
        return
    wrong = []
    for r, pair in zip(rows, pairs):
        got = sigmas[pair]
        for name, value in (("rotation_sigma_deg", got.rotation_deg), ("translation_sigma_deg", got.translation_deg)):
            if not np.isclose(r[name], value, rtol=protocol.SIGMA_RTOL, atol=protocol.SIGMA_ATOL):
                wrong.append(f"{pair[0]} {pair[1]} {name} {r[name]:g} (model: {value:.6g})")
    report.add("pair_sigmas", not wrong, f"{len(rows)} pairs' sigmas recomputed from the model's covariance"
               if not wrong else f"{len(wrong)} sigmas the model does not give: {wrong[:3]}")


def _check_pairs_record(root: PublishedLayout, report: SceneReport, measured: dict, listed: int) -> list[dict] | None:
    """pairs.json against pairs.txt (the same pairs in the same order) and the model (each
    pair's co-visible count and overlap, recomputed); its rows when it holds those pairs."""
    try:
        record = read_json_file(root.pairs_json_path, protocol.PAIRS_RECORD_FILE)
    except InputError as exc:
        report.add("pairs_record", False, exc.message)
        return None
    problems = protocol.pairs_record_problems(record)
    if not problems:
        rows = record["pairs"]
        order = [(r["image1"], r["image2"]) for r in rows]
        if order != list(measured):
            problems.append(f"lists other pairs than {protocol.PAIRS_FILE} ({len(order)} against {listed}, "
                            "or in another order)")
        else:
            wrong = [f"{r['image1']} {r['image2']}" for r in rows
                     if r["covisible"] != measured[(r["image1"], r["image2"])][0]
                     or abs(r["overlap"] - measured[(r["image1"], r["image2"])][1]) > 1e-5]
            if wrong:
                problems.append(f"co-visible counts or overlaps the model does not give: {wrong[:3]}")
            if record["valid_pairs"] < len(rows):
                problems.append(f"valid_pairs {record['valid_pairs']} is fewer than the {len(rows)} pairs listed")
    report.add("pairs_record", not problems, f"{protocol.PAIRS_RECORD_FILE} holds the {listed} pairs with the "
               "model's counts and overlaps and an error bar each" if not problems else "; ".join(problems[:3]))
    return None if problems else record["pairs"]


def _check_members(root: PublishedLayout, report: SceneReport) -> None:
    """The files of a package against the published format (d2p_data/protocol.py)."""
    present = sorted(p.relative_to(root.root).as_posix() for p in root.root.rglob("*") if p.is_file())
    missing = [m for m in protocol.REQUIRED_MEMBERS if m not in present]
    if not any(m.startswith(f"{protocol.IMAGES_DIR}/") for m in present):
        missing.append(f"{protocol.IMAGES_DIR}/*")
    foreign = [m for m in present if not protocol.allowed_member(m)]
    report.add("members", not (missing or foreign),
               f"{len(present)} files, all of the published format" if not (missing or foreign)
               else f"missing {missing[:3]}, not part of the format {foreign[:3]}")


def _check_images_decode(report: SceneReport, root: PublishedLayout, recon) -> None:
    """Every image decodes to its last byte and has its camera's size."""
    sizes = {recon.image(i).name: (recon.image(i).camera.width, recon.image(i).camera.height)
             for i in recon.reg_image_ids()}
    bad = []
    for path in list_images(root.images_dir) if root.images_dir.is_dir() else []:
        name = path.relative_to(root.images_dir).as_posix()
        try:
            size = decoded_size(path)
        except InputError as exc:
            bad.append(f"{name} does not decode ({exc.message})")
            continue
        if name in sizes and size != sizes[name]:
            bad.append(f"{name} is {size[0]}x{size[1]}, its camera {sizes[name][0]}x{sizes[name][1]}")
    report.add("images_decode", not bad, "every image decodes fully and has its camera's size" if not bad
               else "; ".join(bad[:3]))


def _check_manifest(root: PublishedLayout, report: SceneReport) -> None:
    path = root.manifest_path
    if not path.is_file():
        report.add("manifest", False, f"no {MANIFEST_FILE}")
        return
    try:
        listed = parse_manifest(path.read_text(encoding="utf-8"))
    except InputError as exc:
        report.add("manifest", False, exc.message)
        return
    present = {p.relative_to(root.root).as_posix() for p in root.root.rglob("*") if p.is_file()} - {MANIFEST_FILE}
    missing = sorted(set(listed) - present)
    extra = sorted(present - set(listed))
    changed = sorted(n for n in set(listed) & present if sha256_file(root.root / n) != listed[n])
    ok = not (missing or extra or changed)
    report.add("manifest", ok, f"{len(listed)} files match their sha256" if ok else
               f"changed {changed[:3]}, missing {missing[:3]}, not listed {extra[:3]}")


def validate_tarball(path: Path, deep: bool = False) -> SceneReport:
    report = SceneReport(str(path), "tarball")
    with private_temp_dir("validate") as work:
        try:
            unpacked = safe_unpack(path, work)
        except InputError as exc:  # not a tarball at all: one failed check, not an error
            report.add("tar_members", False, exc.message)
            return report
        report.add("tar_members", not unpacked.problems,
                   "regular files and folders under one folder, listed in the manifest that comes first"
                   if not unpacked.problems else "; ".join(unpacked.problems[:3]))
        if unpacked.top is None:
            report.add("scene_folder", False, "the package holds no scene folder" if unpacked.tops == 0
                       else f"the package holds {unpacked.tops} top-level folders, not one scene folder")
            return report
        validate_scene_root(work / unpacked.top, report, packaged=True, deep=deep)
    return report


def validate_path(path: Path, deep: bool = False) -> list[SceneReport]:
    """A tarball, a scene folder (and its package if built), or a dataset root of either.
    deep: also recompute each pair's error bar from the model (seconds a scene)."""
    from .scene import find_scene_dirs, path_kind

    path = Path(path)
    kind = path_kind(path)
    if kind == "tarball":
        return _guarded(lambda p: [validate_tarball(p, deep)], path, "tarball")
    if kind == "scene":
        return _guarded(lambda p: _validate_scene_folder(p, deep), path, "scene folder")
    reports: list[SceneReport] = []
    for scene in find_scene_dirs(path):
        reports.extend(_guarded(lambda p: _validate_scene_folder(p, deep), scene.root, "scene folder"))
    known = {Path(r.path).resolve() for r in reports}
    for tarball in sorted(path.rglob("*.tar.gz")):
        if tarball.resolve() not in known and is_regular_file(tarball):
            reports.extend(_guarded(lambda p: [validate_tarball(p, deep)], tarball, "tarball"))
    if not reports:
        raise InputError("holds no scene folder and no scene tarball", path=path,
                         hint="give a scene folder, a .tar.gz, or a dataset root built by 'd2p-data build'")
    return reports


def _guarded(check, path: Path, kind: str) -> list[SceneReport]:
    """One scene's reports; whatever goes wrong with it is a FAIL row of that scene, so the
    other scenes of a dataset are still validated."""
    try:
        return check(path)
    except Exception as exc:  # noqa: BLE001 - reported as that scene's failed check
        report = SceneReport(str(path), kind)
        report.add("readable", False, exc.one_line() if isinstance(exc, D2PError) else
                   f"could not be checked ({type(exc).__name__}: {exc})")
        return [report]


def _validate_scene_folder(root: Path, deep: bool = False) -> list[SceneReport]:
    from .scene import SceneDir

    report = SceneReport(str(root), "scene folder")
    validate_scene_root(root, report, packaged=False, deep=deep)
    reports = [report]
    package = SceneDir(root).package_path
    if package.is_file():
        reports.append(validate_tarball(package, deep))
    return reports
