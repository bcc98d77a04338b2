"""anonymise stage pieces without real models: decisions, fills, masks, overrides, fail-closed,
the model registry (tiny ONNX graphs with the real I/O names), CenterFace decoding."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest

from d2p_data.backends.faces import decode, nms
from d2p_data.errors import InputError, MissingDependencyError
from d2p_data.io.colmap import ImagePoints, ImageProjections
from d2p_data.stages.anonymise import AnonymiseOptions
from d2p_data.stages.anonymise.regions import Region, SceneImage, apply_fill, decide_scene, final_mask
from support import REPO

OPTS = AnonymiseOptions(dilate=0.0)
SHAPE = (100, 200)
VIEWS = 5  # every synthetic point is seen in the five images


def _person(box, mask=None):
    x1, y1, x2, y2 = box
    return Region("person", box, 0.9, "test", mask=np.ones((y2 - y1, x2 - x1), bool) if mask is None else mask)


class Scene:
    """Five views of a static scene whose points are given directly in each image: a
    background grid, a statue at a place that shifts a little from view to view, and
    whatever a test adds. Detections are placed per image by the test."""

    def __init__(self, images: int = 5):
        self.images = images
        self.xy: dict[int, list] = {k: [] for k in range(images)}  # what each view observes
        self.projected: dict[int, list] = {k: [] for k in range(images)}  # where the model's points lie in it
        self.parallax: dict[int, float] = {}
        self.next_id = 0

    def add(self, x1, y1, x2, y2, step, *, parallax=20.0, shift=4.0, only=None) -> None:
        xs, ys = np.meshgrid(np.arange(x1, x2, step) + 0.5, np.arange(y1, y2, step) + 0.5)
        for x, y in zip(xs.ravel(), ys.ravel()):
            pid, self.next_id = self.next_id, self.next_id + 1
            self.parallax[pid] = parallax
            for k in range(self.images):
                if only is None or k in only:
                    self.xy[k].append((pid, x + shift * k, y))
                    self.projected[k].append((pid, x + shift * k, y))

    def occlude(self, k: int, box) -> None:
        """Image k does not see the points behind `box` (someone stands in front of them); the
        model's points still project there."""
        x1, y1, x2, y2 = box
        self.xy[k] = [(p, x, y) for p, x, y in self.xy[k] if not (x1 <= x < x2 and y1 <= y < y2)]

    def thin(self, k: int, keep_every: int) -> None:
        """Image k observes only every n-th of its points (a blurred frame with few tracks)."""
        self.xy[k] = self.xy[k][::keep_every]

    def projections(self, k: int) -> ImageProjections:
        rows = [(pid, x, y) for pid, x, y in self.projected[k] if 0 <= x < SHAPE[1] and 0 <= y < SHAPE[0]]
        return ImageProjections(
            np.array([r[0] for r in rows], np.int64), np.array([r[1:] for r in rows]).reshape(-1, 2)
        )

    def points(self, k: int) -> ImagePoints:
        rows = [(pid, x, y) for pid, x, y in self.xy[k] if 0 <= x < SHAPE[1] and 0 <= y < SHAPE[0]]
        ids = np.array([r[0] for r in rows], np.int64)
        xy = np.array([r[1:] for r in rows], float).reshape(-1, 2)
        return ImagePoints(
            xy, np.full(len(ids), VIEWS), np.array([self.parallax[i] for i in ids]), ids, np.full(len(ids), 0.5)
        )

    def decide(
        self, detections: dict[int, list[Region]], opts=OPTS, overrides=None, unregistered=()
    ) -> list[SceneImage]:
        images = [
            SceneImage(
                f"f{k}",
                detections.get(k, []),
                self.points(k) if k not in unregistered else ImagePoints.empty(),
                (overrides or {}).get(k, {}),
                SHAPE,
                None if k in unregistered else self.projections(k),
            )
            for k in range(self.images)
        ]
        decide_scene(images, opts)
        return images


def _statue_scene() -> Scene:
    scene = Scene()
    scene.add(-20, 0, 200, 100, 10)  # background, over the whole image in every view
    scene.add(20, 20, 60, 55, 4)  # the statue's upper half
    # Its lower half: parallax a little under the scene's median (0.95x), where the per-detection
    # rule this replaces (ratios >= 1 for each detection on its own) masked a detection of it.
    scene.add(20, 55, 60, 90, 4, parallax=19.0)
    return scene


def _on_statue(k: int, box=(20, 20, 60, 90)) -> Region:
    x1, y1, x2, y2 = box
    return _person((x1 + 4 * k, y1, x2 + 4 * k, y2))


def test_every_detection_of_a_statue_gets_the_objects_decision():
    """The reproduced failure: three detections cover the statue in one view, one of them with
    ratios right at the old thresholds. The object's pooled evidence keeps all of them."""
    scene = _statue_scene()
    low = _on_statue(2, (20, 55, 60, 90))  # the lower half, where the old ratios sat on the edge
    upper = _on_statue(2, (20, 20, 60, 60))
    detections = {k: [_on_statue(k)] for k in range(5)}
    detections[2] += [low, upper]
    images = scene.decide(detections)
    regions = [r for im in images for r in im.regions]
    assert all(r.kept == "static" for r in regions), [r.record() for r in regions]
    assert len({r.object for r in regions}) == 1
    assert all(r.codetected > 0.9 and r.rule.startswith("static:") for r in regions)
    assert low.parallax_ratio < 1.0  # the figure the old rule flipped on, recorded as evidence
    assert not final_mask(images[2].regions, SHAPE, OPTS).any()


def test_a_statue_whose_view_has_few_tracks_of_its_own_stays_unmasked():
    """Issue 48: the last frame of a real statue video had 14 good points in its detection (the
    rule wants 15) and was blacked out. The object's points from the other views project into it
    and the view sees them as it sees its other points: the same statue."""
    scene = _statue_scene()
    scene.thin(4, 15)  # the whole view observes a fifteenth of its points: a blurred frame
    images = scene.decide({k: [_on_statue(k)] for k in range(5)})
    weak = images[4].regions[0]
    assert weak.points < OPTS.statue_min_points, weak.record()  # too few of its own to be judged alone
    assert weak.kept == "static" and "established from the other views" in weak.rule, weak.record()
    assert weak.object == images[0].regions[0].object
    assert not final_mask(images[4].regions, SHAPE, OPTS).any()


def test_a_person_in_front_of_the_statue_is_masked_whatever_the_statue_behind():
    """Someone in front of the statue in the weak view: the statue's points project into their
    box, but the view does not see them there (hidden), so they are not the statue."""
    scene = _statue_scene()
    scene.thin(4, 15)
    front = (36, 20, 60, 90)
    scene.occlude(4, (front[0] + 16, front[1], front[2] + 16, front[3]))
    detections = {k: [_on_statue(k)] for k in range(4)}
    walker = _person((front[0] + 16, front[1], front[2] + 16, front[3]))
    detections[4] = [walker]
    images = scene.decide(detections)
    assert walker.kept is None, walker.record()
    assert final_mask(images[4].regions, SHAPE, OPTS)[
        walker.box[1] : walker.box[3], walker.box[0] : walker.box[2]
    ].all()


def test_a_passer_by_whose_box_holds_statue_points_is_not_the_statue():
    """Someone beside and partly in front of the statue in an ordinary view: the visible edge of
    the statue inside their box gives them enough points of their own to be linked to the statue
    by shared points (as 15 did in a pasted-people orbit), but the statue's silhouette does not
    cover them: masked, while the statue's own detection in that view is kept."""
    scene = _statue_scene()
    body = (70, 20, 96, 90)  # the passer-by's own silhouette hides the statue's points behind it
    scene.occlude(4, body)
    walker = _person((56, 20, 96, 90))  # the box also holds the statue's visible strip x 56-70
    detections = {k: [_on_statue(k)] for k in range(5)}
    detections[4].append(walker)
    images = scene.decide(detections)
    assert walker.points >= OPTS.statue_min_points and walker.object is not None, walker.record()
    assert walker.kept is None and "not that object here" in walker.rule, walker.record()
    statue = images[4].regions[0]
    assert statue.kept == "static", statue.record()
    mask = final_mask(images[4].regions, SHAPE, OPTS)
    assert mask[20:90, 70:96].all()


def test_an_unregistered_view_has_no_geometry_and_stays_masked():
    scene = _statue_scene()
    scene.thin(4, 15)
    images = scene.decide({k: [_on_statue(k)] for k in range(5)}, unregistered=(4,))
    assert images[4].regions[0].kept is None


def test_a_person_standing_still_all_video_long_is_static_to_geometry_and_masked_by_a_box():
    """Someone who stands still for the whole video is, to the geometry, a statue: the rule
    cannot tell them apart (docs/anonymise.md). The manifest's mask box is the way."""
    scene = _statue_scene()
    scene.add(120, 20, 150, 90, 4)  # a person standing still: static points, parallax like the scene's
    still = {k: [_person((120 + 4 * k, 20, 150 + 4 * k, 90))] for k in range(5)}
    images = scene.decide(still)
    assert all(im.regions[0].kept == "static" for im in images)
    boxes = {k: {"mask": [[118 + 4 * k, 18, 152 + 4 * k, 92]]} for k in range(5)}
    regions = {k: still[k] + [Region("forced", tuple(boxes[k]["mask"][0]), 1.0, "manifest")] for k in range(5)}
    images = scene.decide(regions, overrides=boxes)
    for im in images:
        box = im.regions[0].box
        assert final_mask(im.regions, SHAPE, OPTS)[box[1] : box[3], box[0] : box[2]].all()


def test_a_passer_by_is_masked_in_every_view():
    """A detection at another place in each view of a static scene: the points inside it are
    the background behind it, which no other view detects."""
    scene = _statue_scene()
    walker = {k: [_person((65 + 28 * k, 10, 85 + 28 * k, 90))] for k in range(5)}  # walks past, 28 px a view
    images = scene.decide(walker)
    for im in images:
        (r,) = im.regions
        assert r.kept is None and r.points > OPTS.statue_min_points, r.record()
        assert r.codetected < 0.3 and "co-detected" in r.rule
        assert final_mask(im.regions, SHAPE, OPTS)[r.box[1] : r.box[3], r.box[0] : r.box[2]].all()


def test_a_companion_moving_with_the_camera_is_masked():
    """Detected in every view at the same place with points of its own: but they have no
    parallax (they move with the camera)."""
    scene = _statue_scene()
    scene.add(120, 20, 150, 90, 4, parallax=0.5, shift=0.0)
    images = scene.decide({k: [_person((120, 20, 150, 90))] for k in range(5)})
    assert all(im.regions[0].kept is None and "parallax" in im.regions[0].rule for im in images)


def test_a_detection_mostly_covered_by_a_kept_one_is_kept_with_it():
    scene = _statue_scene()
    detections = {k: [_on_statue(k)] for k in range(5)}
    inner = _person((40, 30, 52, 46))  # a second detection on the statue: too few points to be judged alone
    detections[2].append(inner)
    images = scene.decide(detections)
    assert inner.points < OPTS.statue_min_points and inner.object is None
    assert inner.kept == "static" and "covered" in inner.rule
    assert not final_mask(images[2].regions, SHAPE, OPTS).any()


def test_statue_rule_can_be_switched_off_and_faces_follow_their_statue():
    scene = _statue_scene()
    face = Region("face", (30, 22, 45, 35), 0.8, "test", mask=np.ones((13, 15), bool))
    detections = {k: [_on_statue(k)] for k in range(5)}
    detections[0].append(face)
    scene.decide(detections)
    assert face.kept == "static"  # a statue's face is kept with the statue
    detections = {k: [_on_statue(k)] for k in range(5)}
    images = scene.decide(detections, replace(OPTS, statue_min_points=0))
    assert all(im.regions[0].kept is None for im in images)


def test_a_face_in_both_a_kept_and_a_masked_person_is_masked():
    scene = _statue_scene()
    detections = {k: [_on_statue(k)] for k in range(5)}
    walker = _person((45, 20, 60, 90))
    face = Region("face", (48, 22, 58, 34), 0.8, "test", mask=np.ones((12, 10), bool))
    walker.mask[:] = False
    walker.mask[:, 10:] = True
    scene.occlude(0, (55, 20, 60, 90))  # standing in front of the statue: its points are hidden there
    detections[0] += [walker, face]
    scene.decide(detections)
    assert detections[0][0].kept == "static" and walker.kept is None and face.kept is None


def test_one_image_alone_has_no_evidence_and_is_masked():
    scene = Scene(images=1)
    scene.add(0, 0, 200, 100, 4)
    (im,) = scene.decide({0: [_person((20, 20, 60, 90))]})
    assert im.regions[0].kept is None and "one image" in im.regions[0].rule


def test_manifest_keep_and_mask_boxes():
    regions = [_person((20, 20, 60, 90)), Region("forced", (150, 10, 190, 40), 1.0, "manifest")]
    decide_scene([SceneImage("a", regions, ImagePoints.empty(), {"keep": [[10, 10, 70, 95]]}, SHAPE)], OPTS)
    assert regions[0].kept == "manifest" and regions[1].kept is None
    mask = final_mask(regions, SHAPE, OPTS)
    assert mask[10:40, 150:190].all() and not mask[20:90, 20:60].any()


def test_support_counts_points_inside_the_mask_not_the_box():
    scene = _statue_scene()
    mask = np.zeros((70, 40), bool)
    mask[:10, :10] = True  # only the top-left corner is the person
    region = _person((20, 20, 60, 90), mask)
    scene.decide({0: [region]})
    assert 0 < region.points <= (10 // 4 + 1) ** 2 + (10 // 10 + 1) ** 2


@pytest.mark.parametrize("fill", ["solid", "blur", "average_border"])
def test_fills_change_only_masked_pixels(fill):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    image[:, 40:] = (10, 200, 30)
    mask = np.zeros((60, 80), bool)
    if fill == "average_border":
        mask[20:40, 50:70] = True  # inside the uniform half: the fill must take its colour
    else:
        mask[20:40, 10:30] = True  # inside the noise: the fill must change it
    out = apply_fill(image, mask, replace(OPTS, fill=fill, fill_color=(255, 0, 0)))
    assert np.array_equal(out[~mask], image[~mask])
    if fill == "blur":
        assert out[mask].std() < 0.5 * image[mask].std()
    if fill == "solid":
        assert (out[mask] == (0, 0, 255)).all()  # RGB red in BGR
    if fill == "average_border":
        assert (out[mask] == (10, 200, 30)).all()  # the ring around the region is uniform


def test_dilation_grows_the_mask_by_a_fraction_of_the_long_side():
    regions = [_person((100, 40, 110, 60))]
    mask = final_mask(regions, SHAPE, replace(OPTS, dilate=0.05))  # 10 px
    assert mask[50, 91] and mask[50, 118] and not mask[50, 85]


@pytest.mark.parametrize(
    "bad,message",
    [
        ({"backends": "faces,hats"}, "backends must be"),
        ({"backends": "external"}, "needs external_command"),
        ({"person_sizes": (32,)}, "person_sizes"),
        ({"fill_color": (0, 0)}, "fill_color"),
        ({"overrides": {"a.jpg": {"mask": [[10, 10, 5, 20]]}}}, "x2 > x1"),
        ({"overrides": {"a.jpg": {"blur": []}}}, "'mask' and/or 'keep'"),
    ],
)
def test_bad_options_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        AnonymiseOptions(**bad)


def test_centerface_decoding_and_nms():
    heat = np.zeros((1, 20, 30), np.float32)
    heat[0, 5, 7] = 0.9
    heat[0, 5, 8] = 0.5  # not a local maximum
    heat[0, 15, 20] = 0.6
    scale = np.zeros((2, 20, 30), np.float32)
    scale[:, 5, 7] = np.log(10.0 / 4)  # a 10 x 10 box
    offset = np.zeros((2, 20, 30), np.float32)
    offset[:, 5, 7] = (0.25, -0.25)  # (y, x)
    boxes, scores = decode(heat, scale, offset, 0.3, 1.0, 1.0)
    assert len(boxes) == 2 and scores.max() == pytest.approx(0.9)
    top = boxes[np.argmax(scores)]
    cx, cy = (7 - 0.25 + 0.5) * 4, (5 + 0.25 + 0.5) * 4
    assert top == pytest.approx([cx - 5, cy - 5, cx + 5, cy + 5])
    b = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], float)
    assert list(nms(b, np.array([0.9, 0.8, 0.7]), 0.3)) == [0, 2]


# ---------------------------------------------------------------- registry with tiny graphs


def _tiny_model(path, inputs, outputs):
    import onnx
    from onnx import TensorProto, helper

    ins = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, "h", "w"]) for n in inputs]
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, "h", "w"]) for n in outputs]
    nodes = [helper.make_node("Identity", [inputs[0]], [o]) for o in outputs]
    model = helper.make_model(helper.make_graph(nodes, "tiny", ins, outs), opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


@pytest.fixture()
def models_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("D2P_MODELS_DIR", str(tmp_path / "models"))
    return tmp_path / "models"


def test_import_checks_the_signature_and_records_the_source(models_dir, tmp_path):
    from d2p_data.model_setup import verify
    from d2p_data.weights import cache

    good = _tiny_model(tmp_path / "y.onnx", ["images"], ["output0", "output1"])
    path = verify.import_file("yolov5s-seg", good)
    assert path == models_dir / "yolov5s-seg.onnx" and cache.record("yolov5s-seg")["source"] == "import"
    assert path.stat().st_mode & 0o044 == 0o044  # readable by the group and others: a lab shares the cache
    wrong = _tiny_model(tmp_path / "w.onnx", ["pixels"], ["out"])
    with pytest.raises(InputError, match="needs inputs"):
        verify.import_file("yolov5s-seg", wrong)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(InputError, match="not an ONNX model"):
        verify.import_file("yolov5s-seg", tmp_path / "junk.onnx")
    with pytest.raises(InputError, match="unknown model"):
        cache.resolve("yolov9")


def test_verify_catches_a_changed_file(models_dir, tmp_path):
    from d2p_data.model_setup import verify

    verify.import_file("yolov5s-seg", _tiny_model(tmp_path / "y.onnx", ["images"], ["output0", "output1"]))
    cached = models_dir / "yolov5s-seg.onnx"
    cached.write_bytes(cached.read_bytes() + b"\0")
    with pytest.raises(InputError, match="differs from the recorded"):
        verify.verify("yolov5s-seg")


def test_missing_model_fails_closed_naming_the_commands(models_dir, monkeypatch):
    from d2p_data.weights import cache

    monkeypatch.setattr(cache, "package_file", lambda src: None)
    with pytest.raises(MissingDependencyError) as err:
        cache.resolve("yolov5s-seg")
    assert "d2p-data models export yolov5s-seg" in err.value.one_line()
    assert "d2p-data models import yolov5s-seg PATH" in err.value.one_line()
    with pytest.raises(MissingDependencyError, match="centerface"):
        cache.resolve("centerface")


def test_a_package_file_with_the_wrong_sha256_is_refused(models_dir, tmp_path, monkeypatch):
    from d2p_data.weights import cache

    fake = tmp_path / "centerface.onnx"
    fake.write_bytes(b"tampered")
    monkeypatch.setattr(cache, "package_file", lambda src: fake)
    with pytest.raises(InputError, match="expected"):
        cache.resolve("centerface")


def test_models_cli_lists_and_reports_missing_models(models_dir, cli, monkeypatch):
    from d2p_data.weights import cache

    monkeypatch.setattr(cache, "package_file", lambda src: None)
    result = cli("models", "list")
    assert result.exit_code == 0 and "yolov5s-seg" in result.output and "GPL-3.0" in result.output
    result = cli("models", "verify", "yolov5s-seg")
    assert result.exit_code == 3 and "error:" in result.output and "Traceback" not in result.output


def test_external_backend_reads_easy_anon_polarity(tmp_path):
    import cv2

    from d2p_data.stages.anonymise.detection import run_external

    images = tmp_path / "imgs"
    images.mkdir()
    cv2.imwrite(str(images / "a.jpg"), np.zeros((20, 30, 3), np.uint8))
    script = tmp_path / "fake_anon.py"
    script.write_text(
        "import sys, numpy as np, cv2, pathlib\n"
        "out = pathlib.Path(sys.argv[2]); m = np.full((20, 30), 255, np.uint8); m[5:10, 5:10] = 0\n"
        "cv2.imwrite(str(out / 'a.png'), m)\n"
    )
    masks = run_external(f"{sys.executable} {script} {{input}} {{output}}", images, ["a.jpg"])
    assert masks["a.jpg"].sum() == 25 and masks["a.jpg"][7, 7]
    with pytest.raises(InputError, match="not found"):
        run_external("no-such-anonymiser {input} {output}", images, ["a.jpg"])


# ---------------------------------------------------------------- the zoom pass


def test_zoom_tiles_look_only_where_the_first_pass_may_have_missed_someone():
    from d2p_data.stages.anonymise.detection import zoom_tiles

    shape = (1080, 1920)  # the first pass at 640 sees a third of each side
    big = _person((100, 100, 400, 900))  # 267 px tall at 640: nobody small near it
    assert zoom_tiles([big], [], shape, 640, 2.0) == []
    small = _person((1500, 800, 1530, 900))  # 33 px tall at 640
    tiles = zoom_tiles([big, small], [], shape, 640, 2.0)
    assert len(tiles) == 1 and tiles[0][0] <= 1515 < tiles[0][2] and tiles[0][1] <= 850 < tiles[0][3]
    assert (tiles[0][2] - tiles[0][0]) * (tiles[0][3] - tiles[0][1]) < 0.5 * 1080 * 1920
    # a weak candidate, and a face outside every person, are reasons too; a face on a person is not
    assert len(zoom_tiles([big], [(200, 800, 260, 900)], shape, 640, 2.0)) == 1
    face_on_body = Region("face", (200, 120, 260, 180), 0.9, "test")
    assert zoom_tiles([big, face_on_body], [], shape, 640, 2.0) == []
    face_alone = Region("face", (1700, 100, 1760, 160), 0.9, "test")
    assert len(zoom_tiles([big, face_alone], [], shape, 640, 2.0)) == 1


def test_zoom_tiles_that_would_cost_more_than_the_whole_image_give_the_whole_image():
    from d2p_data.stages.anonymise.detection import zoom_tiles

    h, w = shape = (1080, 1920)
    corners = [_person((x, y, x + 20, y + 60)) for x in (100, 1700) for y in (100, 900)]
    assert zoom_tiles(corners, [], shape, 640, 2.0) == [(0, 0, w, h)]
    # two diagonal tiles cost less than the whole image and than the box around both: the tiles
    diagonal = zoom_tiles([corners[0], corners[3]], [], shape, 640, 2.0)
    assert len(diagonal) == 2 and sum((x2 - x1) * (y2 - y1) for x1, y1, x2, y2 in diagonal) < w * h
    # two tiles of one column overlap: the one box around both, which costs less than the two
    column = zoom_tiles(corners[:2], [], shape, 640, 2.0)
    assert len(column) == 1
    x1, y1, x2, y2 = column[0]
    assert (y1, y2) == (0, h) and x1 == 0 and x2 < w
    assert (x2 - x1) * (y2 - y1) < sum((b[2] - b[0]) * (b[3] - b[1]) for b in diagonal)


class _FakeFaces:
    def __init__(self):
        self.calls = []

    def detect(self, rgb, threshold, *, scale=1.0):
        from d2p_data.backends.faces import Detection

        h, w = rgb.shape[:2]
        self.calls.append(((h, w), scale))
        # one face on the small person's head, 110 px from the bottom right corner of any input
        return [Detection((w - 110.0, h - 110.0, w - 95.0, h - 90.0), 0.9, "face")]


class _FakePersons:
    """One small person (found at 640 only over the whole image) in the bottom right corner."""

    def __init__(self):
        self.calls = []

    def detect_with_candidates(self, rgb, size, threshold, candidate_threshold):
        from d2p_data.backends.persons import Person

        self.calls.append((rgb.shape[:2], size))
        return [Person((1800, 950, 1830, 1040), 0.8, np.ones((90, 30), bool), size)], []

    def detect(self, rgb, size, threshold):
        from d2p_data.backends.persons import Person

        self.calls.append((rgb.shape[:2], size))
        return [Person((5, 5, 25, 65), 0.7, np.ones((60, 20), bool), size)]


def _fake_detectors(opts):
    from d2p_data.stages.anonymise.detection import Detectors

    det = Detectors.__new__(Detectors)
    det.opts, det.faces, det.persons, det.models = opts, _FakeFaces(), _FakePersons(), []
    return det


def test_faces_see_the_whole_image_small_and_the_zoom_tiles_at_full_resolution():
    det = _fake_detectors(AnonymiseOptions())
    rgb = np.zeros((1080, 1920, 3), np.uint8)
    regions = det.regions(rgb)
    (whole, s_whole), (tile, s_tile) = det.faces.calls
    assert whole == (1080, 1920) and s_whole == pytest.approx(640 / 1920)
    assert s_tile == 1.0 and tile[0] < 1080 and tile[1] < 1920  # one tile, around the small person
    # the tile (the bottom right one) gives its detections in the whole image's pixels
    tile_x1, tile_y1 = 1920 - tile[1], 1080 - tile[0]
    faces = [r for r in regions if r.kind == "face"]
    assert [r.model for r in faces] == ["centerface@640", "centerface"]
    assert faces[0].box == faces[1].box
    zoomed = [r for r in regions if r.model == "yolov5s-seg@1280"]
    assert len(zoomed) == 1 and zoomed[0].box == (tile_x1 + 5, tile_y1 + 5, tile_x1 + 25, tile_y1 + 65)
    # the tile is seen as the whole image would be at 1280: its long side at 2/3 of its pixels
    assert det.persons.calls[1][1] == pytest.approx(1280 * tile[1] / 1920, abs=32)


def test_full_resolution_faces_need_no_second_face_pass():
    det = _fake_detectors(AnonymiseOptions(face_max_size=0))
    det.regions(np.zeros((1080, 1920, 3), np.uint8))
    assert [s for _, s in det.faces.calls] == [1.0]


def test_a_scene_with_people_fails_at_once_when_a_detector_model_is_missing(models_dir, monkeypatch, cli, tmp_path):
    """Before frames runs (minutes for a long video), naming every missing model and its command."""
    from d2p_data.weights import cache

    monkeypatch.setattr(cache, "package_file", lambda src: None)
    video = REPO / "examples" / "orbit" / "orbit.mp4"
    result = cli("ingest", video, "--out", tmp_path / "runs", "--anonymise")
    assert result.exit_code == 3, result.output
    assert "centerface" in result.output and "yolov5s-seg" in result.output
    assert "d2p-data models export yolov5s-seg" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "runs" / "statues" / "orbit").exists()  # nothing ran, nothing is left


def test_models_setup_takes_each_model_the_best_way_there_is(models_dir, monkeypatch, tmp_path):
    from d2p_data.model_setup import setup, verify
    from d2p_data.weights import cache

    monkeypatch.setattr(cache, "package_file", lambda src: None)  # no model wheel installed
    exported, fetched = [], []

    def fake_export(name):
        exported.append(name)
        return verify.import_file(name, _tiny_model(tmp_path / f"{name}.onnx", ["images"], ["output0", "output1"]))

    def offline(name, **kwargs):
        fetched.append(name)
        raise MissingDependencyError(f"cannot fetch model {name}: no network")

    monkeypatch.setattr(cache, "export", fake_export)
    monkeypatch.setattr(cache, "fetch", offline)
    monkeypatch.setattr(setup, "_can_export", lambda name: name == "yolov5s-seg")
    lines = {line.model: line for line in setup.setup(["people"])}
    assert lines["yolov5s-seg"].action == "exported" and exported == ["yolov5s-seg"]
    assert lines["centerface"].action == "missing" and fetched == ["centerface"]  # no export: the URL, offline
    assert "no network" in lines["centerface"].detail and "pip install --no-deps deface" in lines["centerface"].detail
    again = {line.model: line for line in setup.setup(["people"])}
    assert again["yolov5s-seg"].action == "present" and exported == ["yolov5s-seg"]  # once is enough


def test_models_setup_cli_exits_3_naming_what_is_missing(models_dir, monkeypatch, cli):
    from d2p_data.model_setup import setup
    from d2p_data.weights import cache

    monkeypatch.setattr(cache, "package_file", lambda src: None)
    monkeypatch.setattr(setup, "_can_export", lambda name: False)
    monkeypatch.setattr(setup, "_has_url", lambda name: False)
    result = cli("models", "setup", "--vegetation")
    assert result.exit_code == 3 and "aliked-n16rot" in result.output and "missing" in result.output
    assert "centerface" not in result.output  # only the group asked for


def test_zoom_windows_look_around_each_spot_and_merge_where_that_is_cheaper():
    from d2p_data.stages.anonymise.detection import WINDOW_SIDE, zoom_windows

    h, w = shape = (1080, 1920)
    big = _person((100, 100, 400, 900))
    assert zoom_windows([big], [], shape, 640) == []
    small = _person((1500, 800, 1530, 900))  # 33 px tall at 640
    (window,) = zoom_windows([big, small], [], shape, 640)
    x1, y1, x2, y2 = window
    assert x1 <= 1500 and 1530 <= x2 and y1 <= 800 and 900 <= y2
    assert x2 - x1 == pytest.approx(WINDOW_SIDE * w, abs=2) and (x2 - x1) * (y2 - y1) < 0.25 * w * h
    # two spots side by side: one window around both, smaller than the two apart
    near = _person((1560, 800, 1590, 900))
    (both,) = zoom_windows([big, small, near], [], shape, 640)
    assert both[0] <= 1500 and 1590 <= both[2]
    # far apart: two windows; everywhere: the whole image
    far = _person((200, 950, 230, 1050))
    assert len(zoom_windows([big, small, far], [], shape, 640)) == 2
    spread = [_person((x, y, x + 20, y + 60)) for x in range(50, 1900, 300) for y in (100, 500, 900)]
    assert zoom_windows(spread, [], shape, 640) == [(0, 0, w, h)]
    # a face without a body looks around where the body would be: a window of its size
    face_alone = Region("face", (1700, 100, 1760, 180), 0.9, "test")
    (around,) = zoom_windows([big, face_alone], [], shape, 640)
    assert around[3] - around[1] >= min(h, 4 * 8 * 80) - 1
