"""anonymise stage pieces without real models: decisions, fills, masks, overrides, fail-closed,
the model registry (tiny ONNX graphs with the real I/O names), CenterFace decoding."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest

from d2p_data.backends.faces import decode, nms
from d2p_data.errors import InputError, MissingDependencyError
from d2p_data.stages.anonymise import (AnonymiseOptions, Region, apply_fill, decide, final_mask, is_static,
                                       static_support)

OPTS = AnonymiseOptions(dilate=0.0)
SHAPE = (100, 200)


def _grid_points(x1, y1, x2, y2, step, views, parallax):
    xs, ys = np.meshgrid(np.arange(x1, x2, step) + 0.5, np.arange(y1, y2, step) + 0.5)
    xy = np.stack([xs.ravel(), ys.ravel()], 1)
    return xy, np.full(len(xy), views), np.full(len(xy), float(parallax))


def _points(*parts):
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))


def _person(box):
    x1, y1, x2, y2 = box
    return Region("person", box, 0.9, "test", mask=np.ones((y2 - y1, x2 - x1), bool))


def test_a_well_reconstructed_detection_is_static_and_a_poorly_reconstructed_one_is_not():
    background = _grid_points(0, 0, 200, 100, 10, 5, 20.0)
    statue = _grid_points(20, 20, 60, 90, 4, 12, 60.0)  # denser, longer tracks, wider baseline
    walker = _grid_points(120, 20, 160, 90, 8, 3, 8.0)  # short, low-parallax tracks
    regions = [_person((20, 20, 60, 90)), _person((120, 20, 160, 90))]
    decide(regions, _points(background, statue, walker), {}, OPTS, SHAPE)
    assert [r.kept for r in regions] == ["static", None]
    assert regions[0].points > OPTS.statue_min_points and regions[1].parallax_ratio < 1.0
    mask = final_mask(regions, SHAPE, OPTS)
    assert not mask[20:90, 20:60].any() and mask[20:90, 120:160].all()


def test_statue_rule_can_be_switched_off_and_faces_follow_their_statue():
    background = _grid_points(0, 0, 200, 100, 10, 5, 20.0)
    statue = _grid_points(20, 20, 60, 90, 4, 12, 60.0)
    face = Region("face", (30, 22, 45, 35), 0.8, "test", mask=np.ones((13, 15), bool))
    regions = [_person((20, 20, 60, 90)), face]
    decide(regions, _points(background, statue), {}, OPTS, SHAPE)
    assert regions[1].kept == "static"  # a statue's face is kept with the statue
    regions = [_person((20, 20, 60, 90))]
    decide(regions, _points(background, statue), {}, replace(OPTS, statue_min_points=0), SHAPE)
    assert regions[0].kept is None


def test_a_face_in_both_a_kept_and_a_masked_person_is_masked():
    background = _grid_points(0, 0, 200, 100, 10, 5, 20.0)
    statue = _grid_points(20, 20, 65, 90, 4, 12, 60.0)
    moving = _grid_points(65, 20, 80, 90, 8, 3, 8.0)
    walker = _person((50, 20, 80, 90))  # a passer-by in front of the statue
    walker.mask[:] = False
    walker.mask[:, 15:] = True
    face = Region("face", (66, 22, 78, 34), 0.8, "test", mask=np.ones((12, 12), bool))
    regions = [_person((20, 20, 80, 90)), walker, face]
    decide(regions, _points(background, statue, moving), {}, OPTS, SHAPE)
    assert regions[0].kept == "static" and regions[1].kept is None and regions[2].kept is None


def test_manifest_keep_and_mask_boxes():
    regions = [_person((20, 20, 60, 90)), Region("forced", (150, 10, 190, 40), 1.0, "manifest")]
    no_points = (np.zeros((0, 2)), np.zeros(0, int), np.zeros(0))
    decide(regions, no_points, {"keep": [[10, 10, 70, 95]]}, OPTS, SHAPE)
    assert regions[0].kept == "manifest" and regions[1].kept is None
    mask = final_mask(regions, SHAPE, OPTS)
    assert mask[10:40, 150:190].all() and not mask[20:90, 20:60].any()


def test_support_counts_points_inside_the_mask_not_the_box():
    xy = np.array([[25.5, 25.5], [55.5, 85.5]])
    region = Region("person", (20, 20, 60, 90), 0.9, "t", mask=np.zeros((70, 40), bool))
    region.mask[:10, :10] = True  # only the top-left corner is the person
    s = static_support(region, (xy, np.array([9, 9]), np.array([30.0, 30.0])), OPTS, 200 * 100)
    assert s.points == 1
    assert not is_static(s, OPTS)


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


@pytest.mark.parametrize("bad,message", [
    ({"backends": "faces,hats"}, "backends must be"),
    ({"backends": "external"}, "needs external_command"),
    ({"person_sizes": (32,)}, "person_sizes"),
    ({"fill_color": (0, 0)}, "fill_color"),
    ({"overrides": {"a.jpg": {"mask": [[10, 10, 5, 20]]}}}, "x2 > x1"),
    ({"overrides": {"a.jpg": {"blur": []}}}, "'mask' and/or 'keep'"),
])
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
    from d2p_data.models import registry
    good = _tiny_model(tmp_path / "y.onnx", ["images"], ["output0", "output1"])
    path = registry.import_file("yolov5s-seg", good)
    assert path == models_dir / "yolov5s-seg.onnx" and registry.record("yolov5s-seg")["source"] == "import"
    wrong = _tiny_model(tmp_path / "w.onnx", ["pixels"], ["out"])
    with pytest.raises(InputError, match="needs inputs"):
        registry.import_file("yolov5s-seg", wrong)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(InputError, match="not an ONNX model"):
        registry.import_file("yolov5s-seg", tmp_path / "junk.onnx")
    with pytest.raises(InputError, match="unknown model"):
        registry.resolve("yolov9")


def test_verify_catches_a_changed_file(models_dir, tmp_path):
    from d2p_data.models import registry
    registry.import_file("yolov5s-seg", _tiny_model(tmp_path / "y.onnx", ["images"], ["output0", "output1"]))
    cached = models_dir / "yolov5s-seg.onnx"
    cached.write_bytes(cached.read_bytes() + b"\0")
    with pytest.raises(InputError, match="differs from the recorded"):
        registry.verify("yolov5s-seg")


def test_missing_model_fails_closed_naming_the_commands(models_dir, monkeypatch):
    from d2p_data.models import registry
    monkeypatch.setattr(registry, "package_file", lambda src: None)
    with pytest.raises(MissingDependencyError) as err:
        registry.resolve("yolov5s-seg")
    assert "d2p-data models export yolov5s-seg" in err.value.one_line()
    assert "d2p-data models import yolov5s-seg PATH" in err.value.one_line()
    with pytest.raises(MissingDependencyError, match="centerface"):
        registry.resolve("centerface")


def test_a_package_file_with_the_wrong_sha256_is_refused(models_dir, tmp_path, monkeypatch):
    from d2p_data.models import registry
    fake = tmp_path / "centerface.onnx"
    fake.write_bytes(b"tampered")
    monkeypatch.setattr(registry, "package_file", lambda src: fake)
    with pytest.raises(InputError, match="expected"):
        registry.resolve("centerface")


def test_models_cli_lists_and_reports_missing_models(models_dir, cli, monkeypatch):
    from d2p_data.models import registry
    monkeypatch.setattr(registry, "package_file", lambda src: None)
    result = cli("models", "list")
    assert result.exit_code == 0 and "yolov5s-seg" in result.output and "GPL-3.0" in result.output
    result = cli("models", "verify", "yolov5s-seg")
    assert result.exit_code == 3 and "error:" in result.output and "Traceback" not in result.output


def test_external_backend_reads_easy_anon_polarity(tmp_path):
    from d2p_data.stages.anonymise import run_external
    import cv2
    images = tmp_path / "imgs"
    images.mkdir()
    cv2.imwrite(str(images / "a.jpg"), np.zeros((20, 30, 3), np.uint8))
    script = tmp_path / "fake_anon.py"
    script.write_text("import sys, numpy as np, cv2, pathlib\n"
                      "out = pathlib.Path(sys.argv[2]); m = np.full((20, 30), 255, np.uint8); m[5:10, 5:10] = 0\n"
                      "cv2.imwrite(str(out / 'a.png'), m)\n")
    masks = run_external(f"{sys.executable} {script} {{input}} {{output}}", images, ["a.jpg"])
    assert masks["a.jpg"].sum() == 25 and masks["a.jpg"][7, 7]
    with pytest.raises(InputError, match="not found"):
        run_external("no-such-anonymiser {input} {output}", images, ["a.jpg"])
