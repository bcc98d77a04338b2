"""Review page of the anonymise stage: a contact sheet to check every mask by eye.

`report/anonymise.html` shows one thumbnail per image (the unmasked original with masked
pixels tinted red; detections kept as static structure boxed in green, manifest keep boxes in
cyan, forced boxes in blue), images with kept detections first, then images with masks. The
thumbnails are files in `report/anonymise/`; the page has no scripts and no external links.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from ...io.fsutil import atomic_dir, atomic_write_text
from ...scene import SceneDir

THUMB_SIDE = 480
COLOURS = {"static": (60, 200, 60), "manifest": (220, 200, 0), "forced": (220, 80, 0)}  # BGR


def _thumbnail(original: Path, mask_png: Path, regions: list[dict]) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(original), cv2.IMREAD_COLOR)
    mask = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE) < 128
    vis = bgr.copy()
    vis[mask] = (0.45 * vis[mask] + 0.55 * np.array([40, 40, 230])).astype(np.uint8)
    scale = THUMB_SIDE / max(bgr.shape[:2])
    line = max(2, int(round(2 / scale)))
    for r in regions:
        colour = COLOURS.get(r["kept"] or ("forced" if r["kind"] == "forced" else ""), None)
        if colour:
            x1, y1, x2, y2 = r["box"]
            cv2.rectangle(vis, (x1, y1), (x2 - 1, y2 - 1), colour, line)
    return cv2.resize(vis, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def write_contact_sheet(scene: SceneDir, originals: Path, per_image: list[dict]) -> Path:
    import cv2

    # The largest masks first (a false alarm on an object shows as a big mask in a scene without
    # people), then the images with detections kept unmasked (a statue, or a person kept wrongly).
    order = sorted(
        per_image, key=lambda e: (-e["masked_fraction"], -sum(1 for r in e["regions"] if r["kept"]), e["image"])
    )
    cards = []
    with atomic_dir(scene.contact_sheet_dir) as thumbs:
        for entry in order:
            name = entry["image"]
            thumb = _thumbnail(originals / name, scene.masks_dir / f"{Path(name).stem}.png", entry["regions"])
            thumb_name = f"{Path(name).stem}.jpg"
            cv2.imwrite(str(thumbs / thumb_name), thumb, [cv2.IMWRITE_JPEG_QUALITY, 85])
            kept = [r for r in entry["regions"] if r["kept"]]
            found = [r for r in entry["regions"] if not r["kept"]]
            notes = f"<li>{entry['masked_fraction']:.1%} of the image masked</li>"
            notes += "".join(
                f"<li class='kept'>kept ({html.escape(r['kept'])}): {html.escape(r['kind'])} {r['box']} "
                f"score {r['score']}, {r['sfm_points']} SfM points; {html.escape(r.get('rule', ''))}</li>"
                for r in kept
            )
            notes += "".join(
                f"<li>masked: {html.escape(r['kind'])} <code>{r['box']}</code> score {r['score']}; "
                f"{html.escape(r.get('rule', ''))}</li>"
                for r in found
            )
            cards.append(
                f"<figure><img src='anonymise/{html.escape(thumb_name)}' alt='{html.escape(name)}'>"
                f"<figcaption><b>{html.escape(name)}</b><ul>{notes}</ul></figcaption></figure>"
            )
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(scene.name)}: anonymisation review</title>
<style>
body {{ font-family: sans-serif; margin: 1em; }}
figure {{ display: inline-block; vertical-align: top; margin: 0.4em; width: {THUMB_SIDE}px; }}
img {{ max-width: 100%; }}
figcaption ul {{ margin: 0.2em 0; padding-left: 1.2em; font-size: 0.85em; }}
li.kept {{ color: #0a0; font-weight: bold; }}
</style></head><body>
<h1>{html.escape(scene.name)}: anonymisation review</h1>
<p>Red: masked pixels (masks/*.png, 0 = masked). Green box: a detection kept unmasked because SfM
points back it (static structure, e.g. a statue). Cyan box: kept by a manifest keep box. Blue box:
masked by a manifest mask box. Images come by masked fraction, largest first, then those with kept
detections. A mask on something that is not a person (an object, a poster): release it with a
<code>keep</code> box around the detection's centre, by image, in the scene's
<code>anonymise.overrides</code> in the manifest (<code>{{image: {{keep: [[x1, y1, x2, y2]]}}}}</code>, the
boxes are listed under each image). A kept detection that is a person: add a <code>mask</code> box
there instead.</p>
{"".join(cards)}
</body></html>
"""
    atomic_write_text(scene.contact_sheet_path, page)
    return scene.contact_sheet_path
