"""The HTML report: the data behind every plot (pure Python), the pages written by ingest,
build and `d2p-data report`, and the pages as headless Chromium shows them."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from d2p_data import synthetic
from d2p_data.ingest import ingest
from d2p_data.io import colmap
from d2p_data.manifest import SceneSpec
from d2p_data.scene import SceneDir
from d2p_data.scene_report import facts as F
from d2p_data.scene_report import plots, render_dataset, render_scene
from support import ORBIT, REPO

SECTIONS = ("summary", "cameras", "frames", "errors", "anonymisation", "pairs", "ground-truth")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One published scene (the orbit at 0.5 FPS, with its ground truth) and one rejected at sfm
    (a camera that never moves), in one dataset root."""
    import cv2

    out = tmp_path_factory.mktemp("dataset")
    orbit = dataclasses.replace(ORBIT, ground_truth=REPO / "examples" / "orbit" / "orbit_gt.json")
    published = ingest(orbit, out, overrides={"frames": {"fps": 0.5}, "sfm": {"num_threads": 2}})
    assert published.outcomes[-1].stage == "package" and published.outcomes[-1].status == "done"
    spec = synthetic.OrbitSpec()
    R, t = synthetic.orbit_pose(spec, 0.0)
    still = synthetic.render(spec, R, t, synthetic._Noise(0), synthetic._undistorted_rays(spec))
    rng = np.random.default_rng(0)
    folder = out.parent / "tripod"
    folder.mkdir()
    for k in range(6):
        frame = np.clip(still.astype(np.int16) + rng.integers(-3, 4, still.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"f{k:03d}.png"), frame)
    rejected = ingest(SceneSpec(name="tripod", category="statues", source=folder, anonymise=False), out)
    assert rejected.rejected is not None and rejected.rejected.stage == "sfm"
    return out, published.scene, rejected.scene


def _assets(page: Path) -> list[str]:
    return re.findall(r"(?:src|href)='([^'#]+)'", page.read_text())


# ---------------------------------------------------------------- pages on disk


def test_ingest_writes_a_self_contained_report(dataset):
    _, scene, _ = dataset
    page = scene.report_index_path
    text = page.read_text()
    for section in SECTIONS:
        assert f"id='{section}'" in text, section
    assert "<script" not in text and "http://" not in text and "https://" not in text
    referenced = _assets(page)
    assert len(referenced) > 20
    for ref in referenced:
        assert (page.parent / ref).is_file(), ref  # every image and plot is a file beside the page
    svg = (scene.report_assets_dir / "trajectory.svg").read_text()
    assert "<svg" in svg and not re.search(r"href=\"(?!data:|#)", svg)  # nothing fetched: namespaces only


def test_a_rejected_scene_gets_a_report_that_says_why(dataset):
    _, _, scene = dataset
    text = scene.report_index_path.read_text()
    assert "rejected at sfm" in text and "does not move" in text
    assert "No model" in text
    assert text.count("class='frame ") == 6  # every sampled frame is shown


def test_the_report_is_the_same_bytes_when_written_again(dataset, tmp_path):
    _, scene, _ = dataset
    copy = SceneDir(tmp_path / "orbit")
    shutil.copytree(scene.root, copy.root)
    render_scene(copy)
    first = {p.relative_to(copy.report_dir): p.read_bytes() for p in copy.report_dir.rglob("*") if p.is_file()}
    render_scene(copy)
    second = {p.relative_to(copy.report_dir): p.read_bytes() for p in copy.report_dir.rglob("*") if p.is_file()}
    assert first == second


def test_dataset_page_links_every_scene(dataset, cli):
    out, _, _ = dataset
    result = cli("report", out)
    assert result.exit_code == 0, result.output
    assert "WARNING" not in result.output
    page = Path(result.stdout.strip())
    assert page == out / "index.html"
    text = page.read_text()
    assert "statues/orbit/report/index.html" in text and "statues/tripod/report/index.html" in text
    assert "2 scenes" in text and "1 published" in text and "rejected at sfm" in text
    for ref in _assets(page):
        assert (out / ref).is_file(), ref


def test_dataset_page_lists_time_per_stage(dataset, cli):
    """The page sums what the build cost per scene and stage, from each scene's state.json."""
    from d2p_data.state import SceneState, stage_costs

    out, published, rejected = dataset
    assert cli("report", out).exit_code == 0
    text = (out / "index.html").read_text()
    section = text[text.index("<h2>Time per stage</h2>") :]
    costs = stage_costs(SceneState.load(published))
    assert list(costs)[:3] == ["frames", "sfm", "gate"] and "package" in costs
    assert all(c.seconds > 0 for c in costs.values())
    row = re.search(r"<tr data-costs='statues/orbit'>(.*?)</tr>", section).group(1)
    assert (
        row.count("<td class='num'>")
        == len([s for s in ("frames", "sfm", "gate", "undistort", "anonymise", "pairs", "package") if s in section]) + 2
    )
    assert "<tr data-costs='statues/tripod'>" in section and "<tr data-costs='total'>" in section
    if all(c.peak_rss_mb is not None for c in costs.values()):  # Linux: each stage's own peak
        assert " GB</div>" in row


def test_report_of_a_tarball_needs_nothing_but_the_tarball(dataset, cli, tmp_path):
    _, scene, _ = dataset
    tarball = tmp_path / "orbit.tar.gz"
    shutil.copyfile(scene.package_path, tarball)
    result = cli("report", tarball)
    assert result.exit_code == 0, result.output
    page = Path(result.stdout.strip())
    assert page == tmp_path / "orbit_report" / "index.html"
    text = page.read_text()
    assert "id='cameras'" in text and "trajectory.svg" in text  # the packaged model is enough
    for ref in _assets(page):
        assert (page.parent / ref).is_file(), ref


def test_report_of_something_else_is_one_line(cli, tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    result = cli("report", tmp_path / "notes.txt")
    assert result.exit_code == 2 and "not a scene tarball" in result.output
    result = cli("report", tmp_path)
    assert result.exit_code == 2 and "holds no scene folder" in result.output


# ---------------------------------------------------------------- the data behind the plots


def test_report_figures_are_the_scenes_own(dataset):
    _, scene, _ = dataset
    f = F.gather(scene)
    meta = json.loads(scene.scene_json_path.read_text())
    assert f.verdict_class == "ok"
    assert f.summary["stats.sfm.registered"] == meta["stats"]["sfm"]["registered"]
    assert f.summary["stats.package.sha256"] == meta["stats"]["package"]["sha256"]
    point = meta["gate"]["principal_point"]  # how the intrinsics were decided, said on the page (issue 46)
    assert f.summary["gate.principal_point.reason"] == point["reason"]
    assert f.summary.get("gate.principal_point.weakly_determined") == point.get("weakly_determined")
    index = json.loads(scene.frames_index_path.read_text())
    assert len(f.frames) == len(index["kept"]) + len(index["dropped_blurred"])
    assert sum(r.status == F.PUBLISHED for r in f.frames) == len(list(scene.images_dir.iterdir()))
    m = f.model
    assert m.label.startswith("published model")
    # the published model's mean error is the gate's final error (it measures the undistorted model)
    assert np.mean(m.observation_errors) == pytest.approx(meta["stats"]["gate"]["error_after"], abs=1e-3)
    assert np.array_equal(m.covisibility, m.covisibility.T)
    counts = {n: len(set(colmap.image_points(colmap.read_model(scene.sparse_dir))[n].ids)) for n in m.names}
    assert [m.covisibility[k, k] for k in range(len(m.names))] == [counts[n] for n in m.names]
    assert len(m.track_lengths) == len(m.points) == len(m.triangulation_deg) and m.track_lengths.min() >= 2
    gt = f.ground_truth
    assert gt["names"] == m.names and max(gt["rotation_deg"]) < 0.5
    assert f.pairs["overlaps"] and min(f.pairs["overlaps"]) >= 0.1


def test_frame_strip_shows_the_frames_stages_previews(tmp_path, cli):
    """The report copies the previews the frames stage wrote from the decoded pixels, and scales
    a frame down itself where there is none (a scene from before previews)."""
    from d2p_data.io.previews import PREVIEW_WIDTH

    out = tmp_path / "scene"
    result = cli("frames", REPO / "examples" / "orbit" / "orbit.mp4", "--out", out, "--fps", 0.5)
    assert result.exit_code == 0, result.output
    scene = SceneDir(out)
    names = sorted(p.name for p in scene.frames_dir.iterdir())
    thumbs = scene.report_assets_dir / "frames"
    for name in names:
        assert (thumbs / name).read_bytes() == scene.preview_path(name).read_bytes()
    first = thumbs / names[0]
    scene.preview_path(names[0]).unlink()
    render_scene(scene)
    import cv2

    remade = cv2.imread(str(first))
    assert remade.shape[1] == PREVIEW_WIDTH and first.read_bytes() != scene.frames_dir.joinpath(names[0]).read_bytes()
    shutil.rmtree(scene.previews_dir)
    render_scene(scene)
    assert sorted(p.name for p in thumbs.iterdir()) == names


def test_jpeg_width_reads_the_frame_header(tmp_path):
    import cv2
    from PIL import Image

    from d2p_data.io.images import jpeg_width

    image = np.random.default_rng(0).integers(0, 256, (48, 72, 3), dtype=np.uint8)
    for name, params in (("baseline.jpg", []), ("progressive.jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])):
        cv2.imwrite(str(tmp_path / name), image, params)
        data = (tmp_path / name).read_bytes()
        assert jpeg_width(data) == Image.open(tmp_path / name).size[0] == 72
    Image.fromarray(image).save(tmp_path / "exif.jpg", exif=Image.Exif().tobytes())
    assert jpeg_width((tmp_path / "exif.jpg").read_bytes()) == 72
    cv2.imwrite(str(tmp_path / "x.png"), image)
    assert jpeg_width((tmp_path / "x.png").read_bytes()) is None
    assert jpeg_width((tmp_path / "baseline.jpg").read_bytes()[:20]) is None  # cut before the header


def test_frame_rows_tell_what_became_of_each_frame(tmp_path):
    scene = SceneDir(tmp_path / "s")
    scene.images_dir.mkdir(parents=True)
    (scene.images_dir / "f2.jpg").write_bytes(b"")
    scene.frames_index_path.write_text(
        json.dumps(
            {
                "kept": [{"name": f"f{k}.jpg", "time_s": float(k), "sharpness_rel": 1.0} for k in range(4)],
                "dropped_blurred": [{"name": "f9.jpg", "time_s": 9.0, "sharpness_rel": 0.1}],
            }
        )
    )
    scene.colmap_dir.mkdir()
    scene.sfm_summary_path.write_text(json.dumps({"unregistered": {"f0.jpg": "too few matches"}}))
    scene.gate_report_path.write_text(
        json.dumps(
            {
                "removed": [{"name": "f1.jpg", "reason": "blurred", "image_error": 1.7}],
                "per_image_error": {"f2.jpg": 0.4, "f3.jpg": 0.5},
            }
        )
    )
    rows = {r.name: r for r in F.frame_rows(scene)}
    assert rows["f0.jpg"].status == F.UNREGISTERED and rows["f0.jpg"].reason == "too few matches"
    assert rows["f1.jpg"].status == F.REMOVED and "blurred" in rows["f1.jpg"].reason
    assert rows["f2.jpg"].status == F.PUBLISHED and rows["f2.jpg"].image_error == 0.4
    assert rows["f3.jpg"].status == F.KEPT  # registered, not (yet) published
    assert rows["f9.jpg"].status == F.BLURRED and rows["f9.jpg"].sharpness == 0.1
    assert [r.name for r in F.frame_rows(scene)][-1] == "f9.jpg"  # in time order


def test_distortion_curve_is_the_lens_formula():
    f, k1, k2 = 500.0, -0.05, 0.01
    record = {"camera_id": 1, "model": "RADIAL", "width": 640, "height": 480, "params": [f, 320.0, 240.0, k1, k2]}
    radius, moved = F.distortion_curve(record)
    r = radius / f
    assert np.allclose(moved, f * r * (k1 * r**2 + k2 * r**4), atol=1e-6)
    assert radius[-1] == pytest.approx(400.0)  # out to the farthest corner
    pinhole = {"camera_id": 1, "model": "PINHOLE", "width": 640, "height": 480, "params": [f, f, 320.0, 240.0]}
    assert np.allclose(F.distortion_curve(pinhole)[1], 0.0)


def test_trajectory_views_stand_the_cameras_upright():
    # cameras on a circle in the x-y plane, looking at the centre, up = +z (image y points down)
    angles = np.linspace(0, np.pi, 8)
    centres = np.stack([3 * np.cos(angles), 3 * np.sin(angles), np.full_like(angles, 1.5)], axis=1)
    rotations = []
    for c in centres:
        z = -c / np.linalg.norm(c)
        z -= z @ [0, 0, 1] * np.array([0, 0, 1.0])
        z /= np.linalg.norm(z)
        y = np.array([0, 0, -1.0])
        rotations.append(np.stack([np.cross(y, z), y, z], axis=1))  # world_from_cam columns
    model = F.ModelFacts(
        "m",
        [f"f{k}" for k in range(8)],
        centres,
        np.array(rotations),
        np.zeros((0, 3)),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0),
        {},
        np.zeros((8, 8)),
    )
    a, b, up = plots.view_axes(model)
    assert np.allclose(up, [0, 0, 1]) and abs(a @ up) < 1e-9 and abs(b @ up) < 1e-9
    assert abs(a @ [1, 0, 0]) > 0.99  # the half circle spreads most along x


# ---------------------------------------------------------------- in a real browser


@pytest.fixture(scope="module")
def browser():
    from support.browser import Browser, chromium

    exe = chromium()
    if exe is None:
        pytest.skip("headless Chromium not found (Debian package chromium; .ci/run installs it)")
    b = Browser(exe)
    yield b
    b.close()


def _not_blank(png: bytes) -> float:
    import io

    from PIL import Image

    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("L"), float)
    return float(pixels.std())


def _scene_value(meta: dict, key: str):
    if key == "source.name":
        return Path(meta["source"]["path"]).name
    if key == "source.size":
        return "x".join(map(str, meta["source"]["size"]))
    if key in ("source.colour", "source.published_colour"):  # scene.json's colour record, in words
        from d2p_data.scene_report.facts import colour_text, published_text

        return (colour_text if key == "source.colour" else published_text)(meta["source"]["colour"])
    value = meta
    for part in key.split("."):
        value = value[part]
    return value


def _check_page(browser, page: Path):
    shown = browser.load(page)
    assert shown.errors == []
    broken = [i["src"] for i in shown.images if not i["complete"] or i["width"] == 0]
    assert shown.images and broken == []
    assert _not_blank(shown.screenshot) > 20
    return shown


def test_scene_report_renders_with_the_scenes_figures(browser, dataset):
    _, scene, _ = dataset
    shown = _check_page(browser, scene.report_index_path)
    assert len(shown.images) > 20
    meta = json.loads(scene.scene_json_path.read_text())
    compared = 0
    for key, text in shown.figures.items():
        if not key.startswith(("stats.", "source.", "category", "gate.")):
            continue
        expected = _scene_value(meta, key)
        if isinstance(expected, bool):
            assert text == ("yes" if expected else "no"), key
        elif isinstance(expected, (int, float)):
            assert float(text) == pytest.approx(expected, rel=1e-3), key
        else:
            assert text == str(expected), key
        compared += 1
    assert compared >= 12
    assert shown.figures["gate.principal_point.reason"] == meta["gate"]["principal_point"]["reason"]
    assert shown.figures["verdict"].startswith("published")
    assert float(shown.figures["model.mean_error"]) == pytest.approx(meta["stats"]["gate"]["error_after"], abs=1e-3)


def test_rejected_scene_and_dataset_pages_render(browser, dataset):
    out, _, rejected = dataset
    shown = _check_page(browser, rejected.report_index_path)
    assert shown.figures["verdict"].startswith("rejected at sfm")
    render_dataset(out, scenes_too=False)
    shown = _check_page(browser, out / "index.html")
    assert {Path(link).parent.parent.name for link in shown.links} == {"orbit", "tripod"}


def test_a_broken_image_is_caught(browser, tmp_path):
    page = tmp_path / "broken.html"
    page.write_text("<!doctype html><html><body><h1>x</h1><img src='missing.png'></body></html>")
    shown = browser.load(page)
    assert shown.errors or any(i["width"] == 0 for i in shown.images)
    assert [i["width"] for i in shown.images] == [0]


# ---------------------------------------------------------------- the command line around it


def test_global_flags_work_after_the_subcommand():
    from d2p_data.cli.common import hoist_global_flags

    assert hoist_global_flags(["ingest", "v.mp4", "-v", "--out", "x"]) == ["-v", "ingest", "v.mp4", "--out", "x"]
    assert hoist_global_flags(["status", "s", "-q"]) == ["-q", "status", "s"]
    assert hoist_global_flags(["report", "--", "-v"]) == ["report", "--", "-v"]  # a path called -v


def test_help_shows_every_default(cli):
    text = " ".join(cli("ingest", "--help").output.split())
    assert "[default: the source's file name]" in text and "[default: 1]" in text and "[default: runs]" in text
    text = " ".join(cli("gate", "--help").output.split())
    assert "[default: 1.0]" in text and "scene's recorded values" in text
    assert "--install-completion" in cli("--help").output


def test_status_ingest_and_build_speak_json(dataset, cli, tmp_path):
    _, scene, rejected = dataset
    doc = json.loads(cli("status", scene.root, "--json").stdout)  # logs go to stderr
    assert doc["name"] == "orbit" and [s["status"] for s in doc["stages"]] == ["done"] * 7
    assert doc["report"] == str(scene.report_index_path)
    copy = tmp_path / "runs"
    shutil.copytree(scene.root.parent.parent, copy)
    result = cli(
        "ingest",
        REPO / "examples" / "orbit" / "orbit.mp4",
        "--scene",
        "orbit",
        "--out",
        copy,
        "--fps",
        "0.5",
        "--no-anonymise",
        "--set",
        "sfm.num_threads=2",
        "--json",
        "--ground-truth",
        REPO / "examples" / "orbit" / "orbit_gt.json",
    )
    doc = json.loads(result.stdout)
    assert result.exit_code == 0 and doc["rejected"] is None
    assert [s["status"] for s in doc["stages"]] == ["skipped"] * 7 and doc["report"].endswith("index.html")
    assert doc["ground_truth"]["rotation_median_deg"] < 0.5
    result = cli("ingest", rejected.root / "frames", "--scene", "tripod", "--out", copy, "--json", "--no-anonymise")
    doc = json.loads(result.stdout)
    assert result.exit_code == 4 and doc["rejected"]["stage"] == "sfm"


def test_status_takes_a_dataset_as_validate_and_report_do(dataset, cli, tmp_path):
    """Issue 47: `d2p-data status runs` said "not a scene folder" where validate and report
    take a dataset."""
    _, scene, _ = dataset
    root = scene.root.parent.parent
    result = cli("status", root)
    assert result.exit_code == 0 and f"scene orbit ({scene.root.parent.name})" in result.stdout, result.output
    doc = json.loads(cli("status", root, "--json").stdout)
    assert "orbit" in [s["name"] for s in doc["scenes"]] and len(doc["scenes"]) >= 2
    empty = tmp_path / "empty"
    empty.mkdir()
    result = cli("status", empty)
    assert result.exit_code == 2 and "holds no scene folder" in result.output


def test_eval_has_a_version(cli):
    from typer.testing import CliRunner

    from d2p_eval.cli import app

    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("d2p-eval ")
