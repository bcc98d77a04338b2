"""The scene report (`report/index.html`) and the dataset page (`<dataset>/index.html`).

Self-contained and offline: no scripts, no external links; thumbnails and SVG plots are files in
`report/assets/`, written as a whole beside the page. The report is a maintainer's page, never
packaged: its frame strip shows the sampled frames before masking.
"""

from __future__ import annotations

import html
import shutil
from pathlib import Path
from urllib.parse import quote

import numpy as np

from .. import protocol
from ..errors import InputError
from ..io.fsutil import atomic_dir, atomic_write_text
from ..io.previews import PREVIEW_WIDTH, read_for_preview, write_preview
from ..log import get_logger, progress
from ..parallel import available_cores
from ..readable import readable, stats_text
from ..scene import SceneDir
from . import plots
from .facts import BLURRED, PUBLISHED, REMOVED, UNREGISTERED, SceneFacts, distortion_curve, gather

log = get_logger(__name__)
COMPARE_WIDTH = 320
COVER_WIDTH = 240

STYLE = """
:root { --ink: #1f2328; --muted: #656d76; --line: #d0d7de; --ok: #1a7f37; --bad: #d1242f; --warn: #9a6700;
        --accent: #1f6feb; --paper: #ffffff; --tint: #f6f8fa; }
* { box-sizing: border-box; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: var(--ink); margin: 0;
       background: var(--tint); }
header { background: var(--paper); border-bottom: 1px solid var(--line); padding: 16px 28px; }
header h1 { margin: 0 0 4px; font-size: 22px; }
nav { margin-top: 8px; } nav a { margin-right: 14px; color: var(--accent); text-decoration: none; }
main { padding: 8px 28px 40px; max-width: 1400px; }
section { background: var(--paper); border: 1px solid var(--line); border-radius: 8px; padding: 14px 18px;
          margin: 16px 0; }
section h2 { margin: 0 0 10px; font-size: 17px; }
.verdict { display: inline-block; padding: 3px 10px; border-radius: 12px; font-weight: 600; color: #fff; }
.verdict.ok { background: var(--ok); } .verdict.rejected { background: var(--bad); }
.verdict.failed { background: var(--bad); } .verdict.incomplete { background: var(--warn); }
table { border-collapse: collapse; margin: 6px 0 10px; }
td, th { border-bottom: 1px solid var(--line); padding: 4px 10px 4px 0; text-align: left; vertical-align: top; }
th { color: var(--muted); font-weight: 600; }
td.num { font-variant-numeric: tabular-nums; white-space: nowrap; }
.grid { display: flex; flex-wrap: wrap; gap: 14px; align-items: flex-start; }
figure { margin: 0; }
figure img.plot { max-width: 100%; border: 1px solid var(--line); border-radius: 6px; background: #fff; }
.strip { display: flex; flex-wrap: wrap; gap: 8px; }
.frame { width: 206px; border: 3px solid var(--line); border-radius: 6px; padding: 0; background: #fff;
         font-size: 12px; overflow: hidden; }
.frame img { width: 100%; display: block; }
.frame .cap { padding: 3px 6px; }
.frame.published { border-color: var(--ok); } .frame.dropped { border-color: var(--muted); opacity: 0.75; }
.frame.removed, .frame.unregistered { border-color: var(--bad); }
.status { font-weight: 600; }
.muted { color: var(--muted); }
code { font-size: 12px; background: var(--tint); padding: 1px 4px; border-radius: 4px; word-break: break-all; }
.pair img { width: 320px; max-width: 100%; border: 1px solid var(--line); }
.stage-done { color: var(--ok); } .stage-rejected, .stage-failed { color: var(--bad); font-weight: 600; }
"""


def esc(value) -> str:
    return html.escape(str(value), quote=True)


def asset_url(relative: str) -> str:
    return esc(quote(relative))


def fmt(value) -> str:
    return readable(value)


def _write_thumb(source: Path, target: Path, width: int) -> bool:
    image = read_for_preview(source, width)
    return image is not None and write_preview(target, image, width)


def _figure(src: str, alt: str, caption: str = "", data: str = "") -> str:
    cap = f"<figcaption class='muted'>{esc(caption)}</figcaption>" if caption else ""
    return f"<figure {data}><img class='plot' src='{asset_url(src)}' alt='{esc(alt)}'>{cap}</figure>"


SUMMARY_LABELS = {
    "category": "category",
    "source.name": "source",
    "source.duration_s": "duration (s)",
    "source.size": "source size (px)",
    "source.rotation": "rotation (deg)",
    "source.colour": "colour (as the stream declares it)",
    "source.published_colour": "published colour",
    "stats.frames.decoded": "frames decoded",
    "stats.frames.kept": "frames kept",
    "stats.frames.dropped_blurred": "frames dropped as blurred",
    "stats.sfm.registered": "registered",
    "stats.sfm.total": "of frames",
    "images": "published images",
    "stats.sfm.mappers": "mappers tried (registered, error)",
    "stats.gate.error_before": "reprojection error before the gate (px)",
    "stats.gate.error_after": "reprojection error after the gate (px)",
    "stats.gate.images_removed": "images removed by the gate",
    "gate.principal_point.reason": "principal point",
    "gate.principal_point.weakly_determined": "intrinsics weakly determined",
    "stats.pairs.pairs": "pairs",
    "stats.package.sha256": "package sha256",
    "anonymisation.applied": "people masked",
}


def _summary(f: SceneFacts) -> str:
    rows = "".join(
        f"<tr><th>{esc(SUMMARY_LABELS.get(k, k))}</th><td class='{_cell_class(v)}' data-figure='{esc(k)}'>"
        f"{esc(fmt(v))}</td></tr>"
        for k, v in f.summary.items()
    )
    stages = "".join(
        f"<tr><td>{esc(s.name)}</td><td class='stage-{esc(s.status.replace(' ', '-'))}' data-stage='{esc(s.name)}'>"
        f"{esc(s.status)}</td><td class='num'>{'' if s.seconds is None else f'{s.seconds:.1f} s'}</td>"
        f"<td>{esc(s.reason)}</td><td class='muted'>{esc(stats_text(s.stats))}</td></tr>"
        for s in f.stages
    )
    notes = "".join(f"<p class='muted'>{esc(n)}</p>" for n in f.notes)
    return (
        f"<section id='summary'><h2>Summary</h2><div class='grid'><table>{rows}</table>"
        f"<table><tr><th>stage</th><th>status</th><th>time</th><th>reason</th><th>figures</th></tr>{stages}</table>"
        f"</div>{notes}</section>"
    )


def _cell_class(value) -> str:
    """A figure's cell: numbers in one column of unbroken digits, sentences (a reason, the mappers
    tried) wrapped within the page."""
    return "num" if isinstance(value, (int, float)) and not isinstance(value, bool) else "text"


def _cameras(f: SceneFacts, scene: SceneDir, assets: Path) -> str:
    parts = ["<section id='cameras'><h2>Cameras</h2>"]
    if f.model is not None and len(f.model.names):
        plots.trajectory(f.model, assets / "trajectory.svg")
        parts.append(
            _figure(
                "assets/trajectory.svg",
                "camera trajectory",
                f"{f.model.label}; top: seen from above (the cameras' mean up direction), "
                "side: along the widest spread",
            )
        )
    else:
        parts.append("<p class='muted'>No model: the scene stopped before one was made.</p>")
    rows = []
    curves = []
    for cam in f.cameras:
        check = cam.get("check", {})
        verdict = "plausible" if check.get("plausible", True) else "implausible"
        if "undistorted_area_ratio" in check:
            verdict += f", undistorted area x{check['undistorted_area_ratio']}"
        params = ", ".join(f"{p:.5g}" for p in cam["params"])
        rows.append(
            f"<tr><td>{cam['camera_id']}</td><td>{esc(cam['model'])}</td><td>{cam['width']}x{cam['height']}</td>"
            f"<td><code>{esc(params)}</code></td><td>{esc(verdict)}</td></tr>"
        )
        try:
            radius, moved = distortion_curve(cam)
            curves.append((f"camera {cam['camera_id']} ({cam['model']})", radius, moved, cam["width"] / 2))
        except Exception as exc:  # noqa: BLE001  (an unknown model is shown without its curve)
            log.debug("no distortion curve for camera %s: %s", cam.get("camera_id"), exc)
    for cam in f.published_cameras:
        rows.append(
            f"<tr><td>{cam['camera_id']}</td><td>{esc(cam['model'])} (published)</td>"
            f"<td>{cam['width']}x{cam['height']}</td>"
            f"<td><code>{esc(', '.join(f'{p:.5g}' for p in cam['params']))}</code></td><td></td></tr>"
        )
    if rows:
        parts.append(
            "<table><tr><th>camera</th><th>model</th><th>size</th><th>parameters</th><th>check</th></tr>"
            + "".join(rows)
            + "</table>"
        )
    if curves:
        plots.distortion(curves, assets / "distortion.svg")
        parts.append(
            _figure(
                "assets/distortion.svg",
                "distortion curve",
                "how far the lens moves a point, by its distance from the principal point",
            )
        )
    published = [r.name for r in f.frames if r.status == PUBLISHED]
    chosen = sorted({published[k] for k in (0, len(published) // 2, len(published) - 1)}) if published else []
    pairs = []
    (assets / "compare").mkdir(exist_ok=True)
    for name in chosen:
        stem = Path(name).stem
        original, undistorted = scene.frames_dir / name, scene.images_dir / name
        if (
            original.is_file()
            and _write_thumb(original, assets / "compare" / f"{stem}-original.jpg", COMPARE_WIDTH)
            and _write_thumb(undistorted, assets / "compare" / f"{stem}-undistorted.jpg", COMPARE_WIDTH)
        ):
            pairs.append(
                f"<div class='pair'><div class='muted'>{esc(name)}: original | undistorted (published)</div>"
                f"<img src='{asset_url(f'assets/compare/{stem}-original.jpg')}' alt='{esc(name)} original'> "
                f"<img src='{asset_url(f'assets/compare/{stem}-undistorted.jpg')}' alt='{esc(name)} undistorted'></div>"
            )
    if pairs:
        parts.append("<div class='grid'>" + "".join(pairs) + "</div>")
    parts.append("</section>")
    return "".join(parts)


_FRAME_CLASS = {PUBLISHED: "published", BLURRED: "dropped", REMOVED: "removed", UNREGISTERED: "unregistered"}


def _frames(f: SceneFacts, scene: SceneDir, assets: Path) -> str:
    from concurrent.futures import ThreadPoolExecutor

    (assets / "frames").mkdir(exist_ok=True)

    def thumb_of(row) -> bool:
        stem = Path(row.name).stem
        target = assets / "frames" / f"{stem}.jpg"
        preview = scene.preview_path(row.name)  # written by the frames stage from the decoded pixels
        if preview.is_file():
            shutil.copyfile(preview, target)
            return True
        source = scene.frames_dir / row.name if (scene.frames_dir / row.name).is_file() else scene.images_dir / row.name
        return _write_thumb(source, target, PREVIEW_WIDTH)

    # each thumbnail is its own file (the same bytes whatever the order); OpenCV releases the GIL
    with ThreadPoolExecutor(max_workers=available_cores()) as pool:
        written = list(progress(pool.map(thumb_of, f.frames), total=len(f.frames), desc="report: frames", unit="frame"))
    cards = []
    for row, ok in zip(f.frames, written):
        thumb = f"assets/frames/{Path(row.name).stem}.jpg"
        img = f"<img src='{asset_url(thumb)}' alt='{esc(row.name)}'>" if ok else ""
        facts = []
        if row.time_s is not None:
            facts.append(f"t={row.time_s:.1f} s")
        if row.sharpness is not None:
            facts.append(f"sharpness {row.sharpness:.2f}")
        if row.image_error is not None:
            facts.append(f"{row.image_error:.3f} px")
        reason = f"<div>{esc(row.reason)}</div>" if row.reason else ""
        cards.append(
            f"<div class='frame {_FRAME_CLASS.get(row.status, '')}' data-frame='{esc(row.name)}'>{img}"
            f"<div class='cap'><b>{esc(row.name)}</b> <span class='status'>{esc(row.status)}</span>"
            f"<div class='muted'>{esc(', '.join(facts))}</div>{reason}</div></div>"
        )
    counts = {}
    for row in f.frames:
        counts[row.status] = counts.get(row.status, 0) + 1
    legend = ", ".join(f"{n} {esc(s)}" for s, n in counts.items())
    return (
        f"<section id='frames'><h2>Frames</h2><p class='muted'>Every sampled frame: {legend}. "
        "Sharpness is relative to the median of its window; the error is the image's mean "
        "reprojection error.</p>"
        f"<div class='strip'>{''.join(cards)}</div></section>"
    )


def _errors(f: SceneFacts, assets: Path) -> str:
    if f.model is None or not len(f.model.names):
        return "<section id='errors'><h2>Errors</h2><p class='muted'>No model.</p></section>"
    m = f.model
    plots.error_histogram(m.observation_errors, assets / "errors.svg")
    plots.image_errors(m.names, [m.image_errors[n] for n in m.names], assets / "image-errors.svg")
    plots.histogram(m.track_lengths, assets / "tracks.svg", "track length (images seeing a point)", integer=True)
    plots.histogram(m.triangulation_deg, assets / "angles.svg", "triangulation angle (deg, widest pair of rays)")
    mean = float(np.mean(m.observation_errors)) if len(m.observation_errors) else 0.0
    return (
        "<section id='errors'><h2>Errors</h2>"
        f"<p>{esc(m.label)}: mean reprojection error <b data-figure='model.mean_error'>{mean:.4f}</b> px over "
        f"{len(m.observation_errors)} observations of {len(m.points)} points.</p><div class='grid'>"
        + _figure("assets/errors.svg", "reprojection error histogram")
        + _figure("assets/image-errors.svg", "mean error per image", "mean error per image; red above 1 px")
        + _figure("assets/tracks.svg", "track lengths")
        + _figure("assets/angles.svg", "triangulation angles")
        + "</div></section>"
    )


def _anonymisation(f: SceneFacts, scene: SceneDir, assets: Path) -> str:
    record = f.meta.get("anonymisation", {})
    head = "<section id='anonymisation'><h2>Anonymisation</h2>"
    if not f.anonymisation:
        reason = record.get("reason") or "the anonymise stage has not run"
        return f"{head}<p>Not applied: {esc(reason)}.</p></section>"
    a = f.anonymisation
    plots.masked_fractions(a["masked_fraction"], assets / "masked.svg")
    masked = sum(1 for v in a["masked_fraction"].values() if v > 0)
    link = (
        ("<p><a href='anonymise.html'>The contact sheet</a> shows every image with its masks, the largest first.</p>")
        if a["contact_sheet"]
        else ""
    )
    top = sorted(a["masked_fraction"].items(), key=lambda kv: (-kv[1], kv[0]))[:6]
    thumbs = "".join(
        f"<figure><img class='plot' style='width:280px' src='{asset_url(f'anonymise/{Path(n).stem}.jpg')}' "
        f"alt='{esc(n)}'>"
        f"<figcaption class='muted'>{esc(n)}: {v:.1%} masked</figcaption></figure>"
        for n, v in top
        if v > 0 and (scene.contact_sheet_dir / f"{Path(n).stem}.jpg").is_file()
    )
    kept = "".join(
        f"<tr><td>{esc(k['image'])}</td><td>{esc(k['kind'])}</td><td><code>{esc(k['box'])}</code></td>"
        f"<td>{esc(k.get('kept', ''))}</td><td>{esc(k.get('rule', ''))}</td></tr>"
        for k in a["kept"]
    )
    kept_table = (
        (
            f"<h3>Regions kept unmasked ({len(a['kept'])})</h3><table><tr><th>image</th><th>kind</th><th>box</th>"
            f"<th>kept</th><th>rule</th></tr>{kept}</table>"
        )
        if a["kept"]
        else "<p>No detection was kept unmasked.</p>"
    )
    return (
        f"{head}<p><span data-figure='anonymisation.images_masked'>{masked}</span> of {len(a['masked_fraction'])} "
        f"images have masked pixels ({a['regions']} detections).</p>{link}"
        + _figure("assets/masked.svg", "masked fraction per image")
        + (f"<div class='grid'>{thumbs}</div>" if thumbs else "")
        + kept_table
        + "</section>"
    )


def _pairs(f: SceneFacts, assets: Path) -> str:
    head = "<section id='pairs'><h2>Pairs</h2>"
    if not f.pairs:
        return f"{head}<p class='muted'>No pairs: the pairs stage has not run.</p></section>"
    p = f.pairs
    parts = [
        head,
        f"<p><b data-figure='pairs.count'>{len(p['pairs'])}</b> pairs kept"
        + (
            f" of {p['valid_pairs']} with at least {p['options'].get('min_overlap', 0.1):.0%} overlap"
            if p.get("valid_pairs") is not None
            else ""
        )
        + ".</p><div class='grid'>",
    ]
    if p["overlaps"]:
        plots.histogram(
            np.asarray(p["overlaps"]),
            assets / "overlap.svg",
            "overlap of the pairs kept",
            line=p["options"].get("min_overlap"),
        )
        parts.append(_figure("assets/overlap.svg", "overlap histogram"))
    if f.model is not None and len(f.model.names) > 1:
        plots.covisibility(f.model, p["pairs"], assets / "covisibility.svg")
        parts.append(_figure("assets/covisibility.svg", "co-visibility matrix"))
    parts.append("</div>")
    u = p.get("uncertainty")
    if u and u.get("pairs") and f.model is not None:
        limit = protocol.UNCERTAIN_REFERENCE_DEG
        plots.pair_sigmas(
            f.model,
            p["pairs"],
            p["overlaps"],
            p["rotation_sigma"],
            p["translation_sigma"],
            limit,
            assets / "pair-sigmas.svg",
        )
        parts.append(
            "<p>Reference uncertainty (each pair's error bar: its covariance, the principal point's share "
            "and the floor): median sigma "
            f"<b data-figure='pairs.rotation_sigma'>{u['median_rotation_sigma_deg']:.3f} deg</b> rotation, "
            f"<b data-figure='pairs.translation_sigma'>{u['median_translation_sigma_deg']:.3f} deg</b> "
            f"translation direction; <b data-figure='pairs.uncertain'>{u['share_uncertain']:.1%}</b> of the "
            f"pairs are known less well than {limit:g} deg.</p>"
            + _dominant_terms(p.get("dominant_terms"))
            + _figure("assets/pair-sigmas.svg", "sigma per pair against overlap and baseline")
        )
    parts.append("</section>")
    return "".join(parts)


TERM_WORDS = {
    "covariance": "the bundle adjustment's covariance",
    "principal_point": "the principal point's uncertainty",
    "floor": "the floor for keypoints displaced together",
}


def _dominant_terms(counts: dict | None) -> str:
    """Which term of the bar (docs/stages.md, "What the covariance cannot see") is the widest, as
    counts of pairs for the rotation and for the direction."""
    if not counts:
        return ""
    cells = "".join(
        f"<tr><td>{TERM_WORDS[term]}</td><td data-figure='pairs.dominant.rotation.{term}'>"
        f"{counts['rotation'][term]}</td><td data-figure='pairs.dominant.translation.{term}'>"
        f"{counts['translation'][term]}</td></tr>"
        for term in protocol.SIGMA_TERMS
    )
    return (
        "<p>The widest term of each pair's error bar (pairs, of the rotation's and of the direction's):</p>"
        f"<table class='terms'><tr><th>term</th><th>rotation</th><th>direction</th></tr>{cells}</table>"
    )


def _ground_truth(f: SceneFacts, assets: Path) -> str:
    gt = f.ground_truth
    if gt is None:
        return ""
    head = "<section id='ground-truth'><h2>Ground truth</h2>"
    if "error" in gt:
        return f"{head}<p>Cannot compare with {esc(f.meta.get('ground_truth'))}: {esc(gt['error'])}</p></section>"
    s = gt["summary"]
    plots.ground_truth(gt["names"], gt["rotation_deg"], gt["position_rel"], assets / "ground-truth.svg")
    return (
        f"{head}<p>{s['images']} images compared with <code>{esc(gt['file'])}</code> after a similarity "
        f"alignment: rotation error median <b data-figure='ground_truth.rotation_median_deg'>"
        f"{s['rotation_median_deg']:.3f}</b> deg (max {s['rotation_max_deg']:.3f}), position error median "
        f"{100 * s['position_median_rel']:.2f} % of the extent (max {100 * s['position_max_rel']:.2f} %).</p>"
        + _figure("assets/ground-truth.svg", "ground-truth errors per frame")
        + "</section>"
    )


def _crosscheck(f: SceneFacts) -> str:
    """d2p-data crosscheck's comparison with a second reconstruction, when it ran."""
    c = f.crosscheck
    if not c:
        return ""
    s = c.get("summary", {})
    head = (
        f"<section id='crosscheck'><h2>Crosscheck</h2><p>The published images reconstructed again with "
        f"<b>{esc(c.get('second_backend'))}</b> ({esc(c.get('second_stopped_at'))} {esc(c.get('second_status'))}"
        f"{': ' + esc(c['second_reason']) if c.get('second_reason') else ''})."
    )
    if not s.get("pairs_checked"):
        return head + " No pair could be compared.</p></section>"
    head += (
        f" {s['images_registered_by_both']} of {s['images']} images registered by both, {s['pairs_checked']} of "
        f"{s['pairs']} pairs compared: rotation difference median {fmt(s['median_rotation_diff_deg'])} deg (max "
        f"{fmt(s['max_rotation_diff_deg'])}), translation direction median "
        f"{fmt(s['median_translation_diff_deg'])} deg (max {fmt(s['max_translation_diff_deg'])}); "
        f"<b data-figure='crosscheck.flagged'>{s['pairs_flagged']}</b> pairs flagged ({esc(c.get('rule'))}).</p>"
    )
    worst = sorted(c.get("pairs", []), key=lambda p: -max(p["rotation_diff_deg"], p["translation_diff_deg"]))[:10]
    rows = "".join(
        f"<tr{' class=stage-rejected' if p['flagged'] else ''}><td>{esc(p['image1'])}</td><td>{esc(p['image2'])}</td>"
        f"<td>{fmt(p['rotation_diff_deg'])}</td><td>{fmt(p['rotation_sigma_deg'])}</td>"
        f"<td>{fmt(p['translation_diff_deg'])}</td><td>{fmt(p['translation_sigma_deg'])}</td>"
        f"<td>{'yes' if p['flagged'] else ''}</td></tr>"
        for p in worst
    )
    varied = "".join(
        f"<tr><td>{esc(a['assumption'])}</td><td>{fmt(a['median_rotation_diff_deg'])}</td>"
        f"<td>{fmt(a['max_rotation_diff_deg'])}</td><td>{fmt(a['median_translation_diff_deg'])}</td>"
        f"<td>{fmt(a['max_translation_diff_deg'])}</td><td>{fmt(a['mean_error_px'])}</td></tr>"
        for a in c.get("assumptions", [])
        if a.get("median_rotation_diff_deg") is not None
    )
    if varied:
        varied = (
            "<p>What both reconstructions assumed, varied on the published model (how far the pairs move, deg; "
            "agreement above cannot show these):</p><table><tr><th>assumption</th><th>rotation median</th>"
            "<th>max</th><th>translation median</th><th>max</th><th>error px</th></tr>" + varied + "</table>"
        )
    return (
        head + "<p>The pairs that differ most (deg; sigma: of the difference):</p><table><tr><th>image 1</th>"
        "<th>image 2</th><th>rotation</th><th>sigma</th><th>translation</th><th>sigma</th><th>flagged</th></tr>"
        + rows
        + "</table>"
        + varied
        + "</section>"
    )


def _cover(f: SceneFacts, scene: SceneDir, assets: Path) -> None:
    """The dataset page's thumbnail: the first published (masked) image, else the first frame."""
    for folder in (scene.images_dir, scene.frames_dir):
        if folder.is_dir():
            first = next(
                iter(sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))), None
            )
            if first is not None and _write_thumb(first, assets / "cover.jpg", COVER_WIDTH):
                return


def render_scene(scene: SceneDir, facts: SceneFacts | None = None) -> Path:
    """Write report/index.html and report/assets/ for a scene folder; returns the page."""
    if not scene.exists():
        raise InputError(
            "not a scene folder (no scene.json)",
            path=scene.root,
            hint="give a scene folder, a dataset root or a scene tarball",
        )
    f = facts or gather(scene)
    with atomic_dir(scene.report_assets_dir) as assets:
        sections = [
            _summary(f),
            _cameras(f, scene, assets),
            _frames(f, scene, assets),
            _errors(f, assets),
            _anonymisation(f, scene, assets),
            _pairs(f, assets),
            _ground_truth(f, assets),
            _crosscheck(f),
        ]
        _cover(f, scene, assets)
    nav = (
        "".join(
            f"<a href='#{k}'>{v}</a>"
            for k, v in (
                ("summary", "Summary"),
                ("cameras", "Cameras"),
                ("frames", "Frames"),
                ("errors", "Errors"),
                ("anonymisation", "Anonymisation"),
                ("pairs", "Pairs"),
            )
        )
        + ("<a href='#ground-truth'>Ground truth</a>" if f.ground_truth else "")
        + ("<a href='#crosscheck'>Crosscheck</a>" if f.crosscheck else "")
    )
    tool = f.meta.get("tool", {})
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{esc(f.name)}: d2p-data scene report</title><style>{STYLE}</style></head><body>
<header><h1>{esc(f.name)} <span class="muted">({esc(f.category)})</span></h1>
<span class="verdict {esc(f.verdict_class)}" data-figure="verdict">{esc(f.verdict)}</span>
<span data-figure="verdict_reason">{esc(f.verdict_reason)}</span>
<div class="muted">{esc(tool.get("name", "d2p-data"))} {esc(tool.get("version", ""))}, pycolmap
{esc(tool.get("pycolmap", ""))}; created {esc(f.meta.get("created", ""))}</div>
<nav>{nav}</nav></header>
<main>{"".join(sections)}</main></body></html>
"""
    atomic_write_text(scene.report_index_path, page)
    return scene.report_index_path
