"""The dataset page (`<dataset>/index.html`: a row per scene), and a report for whatever PATH
`d2p-data report` is given: a scene folder, a dataset root or a scene tarball."""

from __future__ import annotations

import shutil
from pathlib import Path

from ..errors import D2PError, InputError
from ..io.fsutil import atomic_dir, atomic_write_text, check_replaceable_dir, is_inside, mark_owned, private_temp_dir
from ..io.package import safe_unpack
from ..log import format_duration, get_logger, progress
from ..scene import TARBALL_SUFFIXES, SceneDir, find_scene_dirs, path_kind
from ..stages import STAGE_NAMES
from ..state import SceneState, stage_costs
from .facts import gather
from .page import STYLE, asset_url, esc, fmt, render_scene

log = get_logger(__name__)

DATASET_PAGE = "index.html"
# The dataset page says who wrote it, so a later run overwrites only its own page.
GENERATOR_META = '<meta name="generator" content="d2p-data">'


def _is_our_page(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return False
    # pages of earlier versions carry no generator tag, but their title says who wrote them
    return GENERATOR_META.encode() in head or b": d2p-data dataset</title>" in head


def render_dataset(root: Path, *, scenes_too: bool = True) -> Path:
    """Write <root>/index.html: a row per scene with its figures, thumbnail, verdict and a link
    to its report (written first when scenes_too, or when it is missing)."""
    root = Path(root)
    folders = [scene.root for scene in find_scene_dirs(root)]
    if not folders:
        raise InputError(
            "holds no scene folder (<category>/<scene>/scene.json)",
            path=root,
            hint="give a dataset root built by 'd2p-data build' or 'ingest --out'",
        )
    rows, costs = [], {}
    for folder in progress(folders, desc="report: scenes", unit="scene"):
        scene = SceneDir(folder)
        rel = folder.relative_to(root).as_posix()
        try:
            costs[rel] = stage_costs(SceneState.load(scene))
            facts = gather(scene)
            if scenes_too or not scene.report_index_path.is_file():
                render_scene(scene, facts)
        except Exception as exc:  # noqa: BLE001 - one broken scene is a row, the others are still shown
            log.debug("report: %s could not be read", rel, exc_info=True)
            reason = exc.one_line() if isinstance(exc, D2PError) else f"could not be read: {exc}"
            rows.append(
                f"<tr data-scene='{esc(rel)}'><td></td><td>{esc(rel)}</td>{'<td></td>' * 5}"
                f"<td><span class='verdict failed'>unreadable</span><div class='muted reason'>"
                f"{esc(reason)}</div></td></tr>"
            )
            continue
        cover = scene.report_assets_dir / "cover.jpg"
        img = (
            f"<img src='{asset_url(f'{rel}/report/assets/cover.jpg')}' alt='{esc(facts.name)}'>"
            if cover.is_file()
            else ""
        )
        s = facts.summary
        figures = [
            s.get("stats.frames.kept"),
            s.get("stats.sfm.registered"),
            s.get("stats.gate.error_after"),
            s.get("stats.pairs.pairs"),
            s.get("anonymisation.applied"),
        ]
        cells = "".join(f"<td class='num'>{'' if v is None else esc(fmt(v))}</td>" for v in figures)
        rows.append(
            f"<tr data-scene='{esc(facts.name)}'><td>{img}</td><td><a href='{asset_url(f'{rel}/report/index.html')}'>"
            f"{esc(facts.name)}</a><div class='muted'>{esc(facts.category)}</div></td>{cells}"
            f"<td><span class='verdict {esc(facts.verdict_class)}'>{esc(facts.verdict)}</span>"
            f"<div class='muted reason'>{esc(facts.verdict_reason)}</div></td></tr>"
        )
    done = sum(1 for r in rows if "class='verdict ok'" in r)
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
{GENERATOR_META}
<title>{esc(root.resolve().name)}: d2p-data dataset</title><style>{STYLE}
td img {{ width: 160px; border-radius: 4px; display: block; }}
.reason {{ max-width: 520px; font-size: 12px; }}</style></head><body>
<header><h1>{esc(root.resolve().name)}</h1><span class="muted" data-figure="scenes">{len(rows)} scenes,
{done} published</span></header>
<main><section><table><tr><th></th><th>scene</th><th>frames kept</th><th>registered</th>
<th>error after the gate (px)</th><th>pairs</th><th>people masked</th><th>verdict</th></tr>
{"".join(rows)}</table></section>
{_cost_table(costs)}</main></body></html>
"""
    path = root / DATASET_PAGE
    if path.exists() and not _is_our_page(path):
        raise InputError(
            f"holds an {DATASET_PAGE} that d2p-data did not write; it is left as it is",
            path=path,
            hint="move it away to write the dataset page",
        )
    atomic_write_text(path, page)
    return path


def _cost_table(costs: dict[str, dict]) -> str:
    """Time per scene and stage (and the peak memory while each ran, where measured), with the sums:
    what the build cost, to plan the next one with."""
    stages = [name for name in STAGE_NAMES if any(name in c for c in costs.values())]
    if not stages:
        return ""

    def cell(cost) -> str:
        if cost is None:
            return "<td class='num'></td>"
        peak = f"<div class='muted'>{cost.peak_rss_mb / 1024:.1f} GB</div>" if cost.peak_rss_mb is not None else ""
        return f"<td class='num'>{esc(format_duration(cost.seconds))}{peak}</td>"

    rows = []
    for rel, scene_costs in costs.items():
        total = sum(c.seconds for c in scene_costs.values())
        peaks = [c.peak_rss_mb for c in scene_costs.values() if c.peak_rss_mb is not None]
        peak = f"{max(peaks) / 1024:.1f} GB" if peaks else ""
        rows.append(
            f"<tr data-costs='{esc(rel)}'><td>{esc(rel)}</td>{''.join(cell(scene_costs.get(s)) for s in stages)}"
            f"<td class='num'>{esc(format_duration(total))}</td><td class='num'>{peak}</td></tr>"
        )
    sums = [sum(c[s].seconds for c in costs.values() if s in c) for s in stages]
    rows.append(
        "<tr data-costs='total'><th>all scenes</th>"
        + "".join(f"<th class='num'>{esc(format_duration(v))}</th>" for v in sums)
        + f"<th class='num'>{esc(format_duration(sum(sums)))}</th><th></th></tr>"
    )
    head = "".join(f"<th>{esc(s)}</th>" for s in stages)
    return (
        f"<section><h2>Time per stage</h2><p class='muted'>Wall time of each stage's last run (under it, "
        f"the process's peak memory while it ran); a stage skipped as unchanged keeps the time of the run "
        f"that made its outputs.</p><table><tr><th>scene</th>{head}<th>total</th><th>peak memory</th></tr>"
        f"{''.join(rows)}</table></section>"
    )


def render_tarball(tarball: Path, out: Path) -> Path:
    """Unpack a scene tarball (safely, as validate does) and write its report to `out`: a new
    folder, or one an earlier report of this tool wrote (replaced as a whole); any other
    existing path is refused before anything is unpacked."""

    out = Path(out)
    check_replaceable_dir(out, "report folder")
    if is_inside(tarball, out):
        raise InputError("the report folder would hold the tarball itself", path=out, hint="give another --out")
    with private_temp_dir("report") as work:
        unpacked = safe_unpack(Path(tarball), work)
        if unpacked.top is None or unpacked.problems:
            raise InputError(
                "not a valid scene tarball: " + "; ".join(unpacked.problems[:2] or ["no scene folder"]),
                path=tarball,
                hint="d2p-data validate tells what is wrong with it",
            )
        scene = SceneDir(work / unpacked.top)
        render_scene(scene)
        with atomic_dir(out) as tmp:
            shutil.copytree(scene.report_dir, tmp, dirs_exist_ok=True)
            mark_owned(tmp, f"the report of {Path(tarball).name}")
        return out / scene.report_index_path.name


def render_path(path: Path, out: Path | None = None) -> Path:
    """A scene folder, a dataset root or a scene tarball -> the page written for it."""
    path = Path(path)
    kind = path_kind(path)
    if kind == "tarball":
        stem = next(path.name[: -len(sfx)] for sfx in TARBALL_SUFFIXES if path.name.endswith(sfx))
        default = path.with_name(f"{stem}_report")
        return render_tarball(path, out or default)
    if kind == "scene":
        return render_scene(SceneDir(path))
    return render_dataset(path)
