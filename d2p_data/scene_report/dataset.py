"""The dataset page (`<dataset>/index.html`: a row per scene), and a report for whatever PATH
`d2p-data report` is given: a scene folder, a dataset root or a scene tarball."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from ..errors import InputError
from ..io.fsutil import atomic_write_text
from ..log import progress
from ..scene import TARBALL_SUFFIXES, SceneDir, find_scene_dirs, path_kind
from .facts import gather
from .page import STYLE, asset_url, esc, fmt, render_scene

DATASET_PAGE = "index.html"


def render_dataset(root: Path, *, scenes_too: bool = True) -> Path:
    """Write <root>/index.html: a row per scene with its figures, thumbnail, verdict and a link
    to its report (written first when scenes_too, or when it is missing)."""
    root = Path(root)
    folders = [scene.root for scene in find_scene_dirs(root)]
    if not folders:
        raise InputError("holds no scene folder (<category>/<scene>/scene.json)", path=root,
                         hint="give a dataset root built by 'd2p-data build' or 'ingest --out'")
    rows = []
    for folder in progress(folders, desc="report: scenes", unit="scene"):
        scene = SceneDir(folder)
        facts = gather(scene)
        if scenes_too or not scene.report_index_path.is_file():
            render_scene(scene, facts)
        rel = folder.relative_to(root).as_posix()
        cover = scene.report_assets_dir / "cover.jpg"
        img = f"<img src='{asset_url(f'{rel}/report/assets/cover.jpg')}' alt='{esc(facts.name)}'>" if cover.is_file() else ""
        s = facts.summary
        figures = [s.get("stats.frames.kept"), s.get("stats.sfm.registered"), s.get("stats.gate.error_after"),
                   s.get("stats.pairs.pairs"), s.get("anonymisation.applied")]
        cells = "".join(f"<td class='num'>{'' if v is None else esc(fmt(v))}</td>" for v in figures)
        rows.append(f"<tr data-scene='{esc(facts.name)}'><td>{img}</td><td><a href='{asset_url(f'{rel}/report/index.html')}'>"
                    f"{esc(facts.name)}</a><div class='muted'>{esc(facts.category)}</div></td>{cells}"
                    f"<td><span class='verdict {esc(facts.verdict_class)}'>{esc(facts.verdict)}</span>"
                    f"<div class='muted reason'>{esc(facts.verdict_reason)}</div></td></tr>")
    done = sum(1 for r in rows if "class='verdict ok'" in r)
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{esc(root.resolve().name)}: d2p-data dataset</title><style>{STYLE}
td img {{ width: 160px; border-radius: 4px; display: block; }} .reason {{ max-width: 520px; font-size: 12px; }}</style></head><body>
<header><h1>{esc(root.resolve().name)}</h1><span class="muted" data-figure="scenes">{len(rows)} scenes,
{done} published</span></header>
<main><section><table><tr><th></th><th>scene</th><th>frames kept</th><th>registered</th>
<th>error after the gate (px)</th><th>pairs</th><th>people masked</th><th>verdict</th></tr>
{''.join(rows)}</table></section></main></body></html>
"""
    path = root / DATASET_PAGE
    atomic_write_text(path, page)
    return path


def render_tarball(tarball: Path, out: Path) -> Path:
    """Unpack a scene tarball (safely, as validate does) and write its report to `out`."""
    from ..io.package import safe_unpack

    work = Path(tempfile.mkdtemp(prefix="d2p-report-"))
    try:
        unpacked = safe_unpack(Path(tarball), work)
        if unpacked.top is None or unpacked.problems:
            raise InputError("not a valid scene tarball: " + "; ".join(unpacked.problems[:2] or ["no scene folder"]),
                             path=tarball, hint="d2p-data validate tells what is wrong with it")
        scene = SceneDir(work / unpacked.top)
        render_scene(scene)
        out = Path(out)
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(scene.report_dir, out)
        return out / scene.report_index_path.name
    finally:
        shutil.rmtree(work, ignore_errors=True)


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
