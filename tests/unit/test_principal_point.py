"""The principal point as a measured quantity and the error bars' extra terms (issue 38 items 2
and 3), on pycolmap's synthetic scenes whose true principal point is known: refined where the
views constrain it, held (with its prior) where they do not, the bars widened by both terms and
recomputed the same way from the record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from d2p_data import error_bars, principal_point
from d2p_data.backends import features
from d2p_data.compare import relative_pose_errors
from d2p_data.io import colmap


def _offset_scene(frames: int, points: int, seed: int, offset=(9.0, -7.0)):
    """(exact model whose camera's principal point is `offset` px off the centre, the same model
    with 0.5 px noise adjusted with its principal point held at the centre)."""
    import pycolmap

    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=frames, num_points3D=points
    )
    pycolmap.set_random_seed(seed)
    exact = pycolmap.synthesize_dataset(options)
    camera = exact.cameras[1]
    camera.principal_point_x = camera.width / 2 + offset[0]
    camera.principal_point_y = camera.height / 2 + offset[1]
    for image_id in exact.reg_image_ids():  # observations that follow the moved principal point
        image = exact.image(image_id)
        for p in image.points2D:
            if p.has_point3D():
                p.xy = camera.img_from_cam(image.cam_from_world() * exact.points3D[p.point3D_id].xyz)
    model = colmap.copy_model(exact)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5
    pycolmap.set_random_seed(seed + 1)
    pycolmap.synthesize_noise(noise, model)
    centred = model.cameras[1]
    centred.principal_point_x, centred.principal_point_y = centred.width / 2, centred.height / 2
    colmap.bundle_adjust(model, refine_focal=True, refine_extra=True)
    return exact, model


def _median_rotation_error(model, exact) -> float:
    names = sorted(model.image(i).name for i in model.reg_image_ids())
    pairs = [(a, b) for k, a in enumerate(names) for b in names[k + 1 :]]
    rot, _ = relative_pose_errors(colmap.world_from_cam_poses(model), colmap.world_from_cam_poses(exact), pairs)
    return float(np.median(rot))


def test_a_constrained_principal_point_is_refined_to_the_true_one():
    exact, model = _offset_scene(20, 800, 3)
    before = _median_rotation_error(model, exact)
    refined, record = principal_point.decide(model, fixed=False, refine_focal=True, refine_extra=True)
    assert record["refined"], record
    shift = np.array(record["shift_px"])
    assert np.linalg.norm(shift - [9.0, -7.0]) < 3 * max(record["sigma_px"]) + 0.5, record
    after = _median_rotation_error(refined, exact)
    print(f"principal point 11.4 px off: rotation error {before:.4f} -> {after:.4f} deg, record {record}")
    assert after < 0.5 * before
    # the model it was given is left as it was
    assert model.cameras[1].principal_point_x == model.cameras[1].width / 2


def test_a_systematic_displacement_widens_the_point_and_hands_it_to_the_prior():
    """Keypoints displaced together by as much as the prior: the images no longer measure the point
    better than the model of real cameras does, so both coordinates say the prior sets them: the
    point is the centre, adjusted there, with the prior's standard deviation."""
    _, model = _offset_scene(20, 800, 3)
    prior = principal_point.prior_sigma_px(model.cameras[1].width, model.cameras[1].height)
    _, free = principal_point.decide(model, fixed=False, refine_focal=True, refine_extra=True)
    placed, record = principal_point.decide(
        model, fixed=False, refine_focal=True, refine_extra=True, systematic_px=prior
    )
    assert free["determined_by"] == ["images", "images"] and not free["weakly_determined"]
    assert record["determined_by"] == ["prior", "prior"] and record["weakly_determined"] is True
    assert all(seen >= prior for seen in record["fitted_sigma_px"])
    assert record["sigma_px"] == pytest.approx([prior, prior], rel=1e-4) and min(record["sigma_px"]) > 2 * max(
        free["sigma_px"]
    )
    assert record["shift_px"] == [0.0, 0.0] and [c["shift_px"] for c in record["candidates"]] == [[0.0, 0.0]]
    camera = placed.cameras[1]
    assert (camera.principal_point_x, camera.principal_point_y) == (camera.width / 2, camera.height / 2)


def test_the_point_is_the_product_of_the_measurement_and_the_prior_per_coordinate():
    """A ring's measurement: x seen to 1 px, y to 20 px, correlated a little. x keeps its fit, y is
    pulled to the centre by the prior, the sigmas are the combined normal's; a coordinate the
    images do not see at all gives the prior, not an overflow."""
    prior = 8.0
    cov = np.array([[1.0, 2.0], [2.0, 400.0]])
    mean, combined = principal_point.combine((12.0, 30.0), cov, prior)
    information = np.linalg.inv(cov) + np.eye(2) / prior**2
    expected_cov = np.linalg.inv(information)
    np.testing.assert_allclose(combined, expected_cov, rtol=1e-9)
    np.testing.assert_allclose(mean, expected_cov @ np.linalg.solve(cov, [12.0, 30.0]), rtol=1e-9)
    assert abs(mean[0] - 12.0 * 64 / 65) < 0.3 and mean[1] < 30.0 * 64 / 400 + 1
    assert math.sqrt(combined[0, 0]) < 1.0 and 7.0 < math.sqrt(combined[1, 1]) < prior
    blind, blind_cov = principal_point.combine((5.0, 1e6), [[1.0, 0.0], [0.0, 1e300]], prior)
    assert abs(blind[1]) < 1e-6 and math.sqrt(blind_cov[1, 1]) == pytest.approx(prior)
    assert blind[0] == pytest.approx(5.0 * 64 / 65)


def test_the_disagreement_with_the_prior_is_counted_in_sigmas():
    """sqrt(chi^2 / dof) over the coordinates the images see, through the sum of both
    covariances: a fit 65 +- 7.9 px against a 8.6 px prior (a narrow ring's x) is 5.6 sigma
    off, one 3 px off a quarter of a sigma; nothing seen, nothing to disagree."""
    prior = 8.6
    cov = np.diag([7.9**2, 40.0**2])
    seen = np.array([True, False])
    assert principal_point.disagreement((65.0, 370.0), cov, seen, prior) == pytest.approx(
        65.0 / math.hypot(7.9, prior), rel=1e-9
    )
    assert principal_point.disagreement((3.0, 370.0), cov, seen, prior) == pytest.approx(
        3.0 / math.hypot(7.9, prior), rel=1e-9
    )
    assert principal_point.disagreement((65.0, 370.0), cov, np.array([False, False]), prior) == 0.0
    both = principal_point.disagreement((30.0, -30.0), np.diag([1.0, 1.0]), np.array([True, True]), prior)
    assert both == pytest.approx(math.sqrt((900 / (1 + prior**2)) * 2 / 2), rel=1e-9)


def test_a_ring_keeps_the_coordinate_it_measures_and_holds_the_other(monkeypatch):
    """decide places the model's point at the combined mean and re-adjusts it there: a fit that
    sees x well and y poorly moves x by its fit and y hardly at all, and says which set which
    (the point truly on the centre line: held there, y costs x nothing)."""
    exact, model = _offset_scene(20, 800, 3, offset=(9.0, 0.0))
    prior = principal_point.prior_sigma_px(model.cameras[1].width, model.cameras[1].height)
    real = colmap.principal_point_fit(model, refine_focal=True, refine_extra=True)
    seen_badly = colmap.PrincipalPointFit(
        real.model,
        (real.shift_px[0], 40.0),
        (real.sigma_px[0], 10 * prior),
        ((real.sigma_px[0] ** 2, 0.0), (0.0, 100 * prior**2)),
        real.residual_sigma_px,
    )
    monkeypatch.setattr(colmap, "principal_point_fit", lambda *args, **kwargs: seen_badly)
    placed, record = principal_point.decide(model, fixed=False, refine_focal=True, refine_extra=True)
    assert record["determined_by"] == ["images", "prior"] and record["weakly_determined"] is True
    # the most probable x with y held: the fit's, within half its sigma (y's own fit, 0.13 px)
    assert record["shift_px"][0] == pytest.approx(real.shift_px[0], abs=0.5 * real.sigma_px[0])
    assert abs(record["shift_px"][1]) < 0.5 and record["sigma_px"][1] == pytest.approx(prior, rel=0.01)
    camera = placed.cameras[1]
    assert camera.principal_point_y - camera.height / 2 == pytest.approx(record["shift_px"][1], abs=1e-6)
    assert placed is not model and model.cameras[1].principal_point_x == model.cameras[1].width / 2
    assert _median_rotation_error(placed, exact) < _median_rotation_error(model, exact)


def test_intrinsics_the_images_do_not_determine_hold_the_point_and_say_so(monkeypatch):
    """A singular covariance of the intrinsics (as on a narrow-field ring) is not a failure of
    the scene: the point is held at the centre with its prior, the record says why, and it
    stays valid JSON (no infinities)."""
    import json

    import pycolmap

    _, model = _offset_scene(8, 300, 4)
    monkeypatch.setattr(pycolmap, "estimate_ba_covariance", lambda *args, **kwargs: None)
    held, record = principal_point.decide(model, fixed=False, refine_focal=True, refine_extra=True)
    prior = principal_point.prior_sigma_px(model.cameras[1].width, model.cameras[1].height)
    assert held is model and not record["refined"] and record["weakly_determined"] is True
    assert record["sigma_px"] == [round(prior, 4)] * 2 and "do not determine" in record["reason"]
    assert record["determined_by"] == ["prior", "prior"]
    json.dumps(record, allow_nan=False)


def test_given_intrinsics_and_per_image_cameras_are_not_refined():
    _, model = _offset_scene(8, 300, 4)
    same, record = principal_point.decide(model, fixed=True, refine_focal=False, refine_extra=False)
    assert same is model and not record["refined"] and record["sigma_px"] == [0.0, 0.0]


def test_a_rendered_scene_holds_the_point_at_the_centre_and_its_bars_are_the_covariance():
    _, model = _offset_scene(20, 800, 3)
    held, record = principal_point.decide(
        model, fixed=False, refine_focal=True, refine_extra=True, systematic_px=1.0, rendered=True
    )
    assert held is model and not record["refined"] and record["sigma_px"] == [0.0, 0.0]
    assert "rendered" in record["reason"]
    camera = {"camera_id": 1, "model": "SIMPLE_RADIAL", "width": 640, "height": 480, "params": [300.0, 320, 240, 0.0]}
    real = {
        "gate": {"principal_point": {"sigma_px": [3.2, 3.2]}, "cameras": [camera]},
        "options": {"sfm": {"feature_backend": "sift", "max_image_size": 1600}},
    }
    rendered = {
        "gate": {"principal_point": record, "cameras": [camera]},
        "options": {"sfm": {**real["options"]["sfm"], "rendered": True}},
    }
    real["gate"]["systematic_deg"] = rendered["gate"]["systematic_deg"] = features.get("sift").systematic_deg
    floor = error_bars.floor_deg(features.get("sift").systematic_deg)
    assert error_bars.inputs(real).principal_point_tilt_deg[0] == pytest.approx(math.degrees(3.2 / 300))
    # a renderer's principal point is exact; its video still displaces keypoints: the floor stays
    assert error_bars.inputs(rendered) == error_bars.ErrorBarInputs((0.0, 0.0), floor, True)
    # only a declared true counts: a string or a number is not a declaration
    assert not error_bars.rendered({"rendered": "yes"}) and not error_bars.rendered({"rendered": 1})


def test_the_error_bar_grows_with_each_term_and_is_recomputed_from_the_record():
    _, model = _offset_scene(12, 400, 6)
    names = sorted(model.image(i).name for i in model.reg_image_ids())
    pairs = [(names[0], names[5]), (names[2], names[9])]
    own = colmap.published_pair_sigmas(model, pairs)
    with_point = colmap.published_pair_sigmas(model, pairs, (0.3, 0.3))
    with_both = colmap.published_pair_sigmas(model, pairs, (0.3, 0.3), 0.05)
    for pair in pairs:
        a, b, c = own.pairs[pair], with_point.pairs[pair], with_both.pairs[pair]
        assert b.rotation_deg > a.rotation_deg and b.translation_deg > a.translation_deg
        assert math.isclose(c.rotation_deg**2, b.rotation_deg**2 + 0.05**2, rel_tol=1e-6)
        assert math.isclose(c.translation_deg**2, b.translation_deg**2 + 0.05**2, rel_tol=1e-6)
    camera = model.cameras[1]
    record = {
        "camera_id": 1,
        "model": "SIMPLE_RADIAL",
        "width": camera.width,
        "height": camera.height,
        "params": [1000.0, camera.width / 2, camera.height / 2, 0.0],
    }
    meta = {
        "gate": {"principal_point": {"sigma_px": [5.0, 2.5]}, "cameras": [record], "systematic_deg": 0.04},
        "options": {"sfm": {"feature_backend": "sift", "max_image_size": 1600}},
    }
    inputs = error_bars.inputs(meta)
    assert inputs.principal_point_tilt_deg == pytest.approx((math.degrees(5e-3), math.degrees(2.5e-3)))
    assert inputs.floor_deg == pytest.approx(math.sqrt(2) * features.get("sift").systematic_deg)
    # the floor is an angle: a shorter lens does not widen it
    short = {**meta, "gate": {**meta["gate"], "cameras": [{**record, "params": [300.0, *record["params"][1:]]}]}}
    assert error_bars.inputs(short).floor_deg == inputs.floor_deg
    # a learned backend at 1024 px on a 2048 px image: displaced twice as much
    learned = {
        **meta,
        "options": {"sfm": {"feature_backend": "aliked_lightglue", "aliked_lightglue": {"max_image_size": 1024}}},
    }
    wide = {
        "options": learned["options"],
        "gate": {**meta["gate"], "systematic_deg": 0.12, "cameras": [{**record, "width": 2048, "height": 1536}]},
    }
    assert error_bars.inputs(wide).floor_deg == pytest.approx(
        error_bars.floor_deg(2 * features.get("aliked_lightglue").systematic_deg)
    )
    # a record that disagrees with the rule is refused (validate reports it)
    with pytest.raises(ValueError, match="systematic_deg"):
        error_bars.inputs({**meta, "gate": {**meta["gate"], "systematic_deg": 0.001}})
    # a scene gated when the floor was pixels recomputes as published: 1 px at f = 1000 px
    legacy = {**meta, "gate": {k: v for k, v in meta["gate"].items() if k != "systematic_deg"}}
    assert error_bars.inputs(legacy).floor_deg == pytest.approx(math.degrees(math.sqrt(2) * 1.0 / 1000.0))
    # a scene gated before the rule: neither term
    assert error_bars.inputs({"gate": {}, "options": {}}) == error_bars.ErrorBarInputs((0.0, 0.0), 0.0, False)
    assert inputs.square_pixels


def test_a_square_pixel_camera_counts_one_focal_length():
    """fx and fy of a published PINHOLE camera that agree count as one unknown: counted apart, the
    aspect ratio trades against the cameras' pitch and widens the bar (the orbit demo: 2x)."""
    _, model = _offset_scene(12, 400, 6)
    pinhole = colmap.copy_model(model)
    colmap.change_camera_model(pinhole, 1, "PINHOLE")
    names = sorted(model.image(i).name for i in model.reg_image_ids())
    pairs = [(names[0], names[5]), (names[2], names[9]), (names[1], names[11])]
    apart = colmap.published_pair_sigmas(pinhole, pairs)
    one = colmap.published_pair_sigmas(pinhole, pairs, square_pixels=True)
    simple = colmap.copy_model(model)
    colmap.change_camera_model(simple, 1, "SIMPLE_PINHOLE")
    reference = colmap.relative_pose_sigmas(simple, pairs, refine_focal=True, refine_extra=False)
    for pair in pairs:
        assert one.pairs[pair].rotation_deg == pytest.approx(reference.pairs[pair].rotation_deg, rel=1e-6)
        assert one.pairs[pair].rotation_deg <= apart.pairs[pair].rotation_deg * (1 + 1e-9)


def test_a_common_tilt_moves_a_pair_as_its_geometry_says():
    """The principal point's share: turned together by a small tilt d about the y axis, a pair
    turned about that same axis keeps its rotation, one turned about x moves by about 2 sin(a/2) d,
    and a translation along x moves by d."""
    from d2p_data.io.colmap.published_sigmas import _rotation, tilt_shares

    about_y, about_x = _rotation(1, 30.0), _rotation(0, 30.0)
    rot, direction = tilt_shares(about_y, np.array([1.0, 0.0, 0.0]), (0.1, 0.0))
    assert rot < 1e-6 and direction == pytest.approx(0.1, rel=1e-3)
    rot, direction = tilt_shares(about_x, np.array([0.0, 1.0, 0.0]), (0.1, 0.0))
    assert rot == pytest.approx(2 * math.sin(math.radians(15.0)) * 0.1, rel=0.02) and direction < 1e-6


@pytest.mark.parametrize("value", [[-1.0, 1.0], [float("nan"), 1.0], [1.0], "2", [True, 1.0], [1e9, 1.0]])
def test_a_recorded_sigma_that_cannot_be_used_is_refused(value):
    with pytest.raises(ValueError):
        principal_point.recorded_sigma({"gate": {"principal_point": {"sigma_px": value}}})


def test_a_coordinate_that_wanders_is_not_published_where_it_wandered(monkeypatch):
    """A fit far from linear (y moved 280 px, its covariance saying 29, wider than the prior): y
    is the prior's and no candidate puts it where it wandered; x keeps its fit and the point
    published is the point of the lowest objective, adjusted there."""
    _, model = _offset_scene(20, 800, 3, offset=(9.0, 0.0))
    real = colmap.principal_point_fit(model, refine_focal=True, refine_extra=True)
    wandered = colmap.PrincipalPointFit(
        real.model,
        (real.shift_px[0], -280.0),
        (real.sigma_px[0], 29.0),
        ((real.sigma_px[0] ** 2, 0.0), (0.0, 29.0**2)),
        real.residual_sigma_px,
    )
    monkeypatch.setattr(colmap, "principal_point_fit", lambda *args, **kwargs: wandered)
    placed, record = principal_point.decide(model, fixed=False, refine_focal=True, refine_extra=True)
    assert all(c["shift_px"][1] == 0.0 for c in record["candidates"]), record
    best = min(record["candidates"], key=lambda c: c["objective"])
    assert record["shift_px"] == best["shift_px"] and record["shift_px"][0] == pytest.approx(real.shift_px[0], abs=0.1)
    assert record["determined_by"] == ["images", "prior"]
    camera = placed.cameras[1]
    assert camera.principal_point_x - camera.width / 2 == pytest.approx(record["shift_px"][0], abs=1e-6)


def test_the_most_probable_point_is_found_between_the_candidates():
    """Parabolic steps along a coordinate reach the mode of an objective that is not quadratic
    (a cost flat on one side, as a narrow ring's x trading against the distortion), from a
    candidate a sigma and a half away, in the two steps the refinement takes; a flat or
    concave stretch keeps the point it has."""
    calls = []

    def objective(shift):
        calls.append(shift)
        d = shift[0] - 25.0
        return (d / 6.0) ** 2 + (0.002 * d**3 if d > 0 else 0.0)

    best = (35.5, 0.0)
    for fraction in principal_point.REFINE_STEPS:
        best = principal_point._parabolic_step(objective, best, 0, fraction * 5.8)
    assert abs(best[0] - 25.0) < 1.0 and best[1] == 0.0
    assert len(calls) <= 4 * len(principal_point.REFINE_STEPS)
    assert principal_point._parabolic_step(lambda s: -abs(s[1]), (3.0, 0.0), 1, 2.0) in ((3.0, -2.0), (3.0, 2.0))
    assert principal_point._parabolic_step(lambda s: 1.0, (3.0, 0.0), 0, 2.0) == (3.0, 0.0)


def test_the_images_answer_along_a_seen_coordinate_is_their_cost_with_the_other_held():
    """With y the prior's (held at the centre), the images' x is the vertex of their cost along
    x, its variance the cost's curvature (over the weight their spread gives) plus the
    systematic share, and not the free fit (x +65 with y wandering): the narrow ring's case.
    Where both are seen the free fit and its covariance are kept."""
    prior, truth, width = 8.6, 31.0, 4.3

    def cost(x):
        return ((x - truth) / width) ** 2

    images = {(x, 0.0): cost(x) for x in (0.0, 20.0, 26.0, 28.0, 65.0)}
    images[(26.0, 5.0)] = 0.0  # another line: not on x's
    seen = np.array([True, False])
    fit_cov = np.array([[7.9**2, 70.0], [70.0, 40.0**2]])
    at, cov = principal_point._conditional_fit(images, (26.0, 0.0), seen, (65.0, 370.0), fit_cov, 1.5)
    assert at[0] == pytest.approx(truth, abs=1e-6) and at[1] == 0.0
    assert cov[0, 0] == pytest.approx(width**2 + 1.5, rel=1e-6) and cov[0, 1] == cov[1, 0] == 0.0
    assert cov[1, 1] == fit_cov[1, 1]
    assert principal_point.disagreement(at, cov, seen, prior) == pytest.approx(
        truth / math.sqrt(width**2 + 1.5 + prior**2), rel=1e-6
    )
    _, tempered = principal_point._conditional_fit(images, (26.0, 0.0), seen, (65.0, 370.0), fit_cov, 1.5, 0.5)
    assert tempered[0, 0] == pytest.approx(2 * width**2 + 1.5, rel=1e-6)
    both, both_cov = principal_point._conditional_fit(
        images, (26.0, 0.0), np.array([True, True]), (9.0, -7.0), fit_cov, 1.5
    )
    assert list(both) == [9.0, -7.0] and np.array_equal(both_cov, fit_cov)
    concave = {(x, 0.0): -(x**2) for x in (0.0, 1.0, 2.0)}
    kept, kept_cov = principal_point._conditional_fit(concave, (1.0, 0.0), seen, (65.0, 370.0), fit_cov, 1.5)
    assert list(kept) == [65.0, 0.0] and np.array_equal(kept_cov, fit_cov)


def test_the_cost_split_by_track_sums_to_the_whole_and_a_known_camera_is_put_in():
    """The probe's two adapter helpers (benchmarks/principal_point_probe.py): the per-point costs
    add up to the adjustment's cost, and a camera put in is the one asked for, poses untouched;
    parameters of the wrong count are refused."""
    exact, model = _offset_scene(8, 200, 5)
    by_point = colmap.squared_errors_by_point(model)
    assert set(by_point) == set(model.points3D)
    assert math.isclose(sum(by_point.values()), colmap.squared_error_sum(model), rel_tol=1e-9)
    assert colmap.squared_error_sum(exact) < 1e-12  # the exact observations: no error anywhere
    camera = exact.cameras[1]
    params = [float(camera.mean_focal_length()), camera.principal_point_x, camera.principal_point_y, 0.0]
    before = (model.cameras[1].model_name, list(model.cameras[1].params))
    held = colmap.with_camera(model, "SIMPLE_RADIAL", params)
    put = held.cameras[1]
    assert put.model_name == "SIMPLE_RADIAL" and list(put.params) == pytest.approx(params)
    assert (model.cameras[1].model_name, list(model.cameras[1].params)) == before  # a copy: the model as it was
    first = min(model.reg_image_ids())
    assert np.allclose(held.image(first).cam_from_world().matrix(), model.image(first).cam_from_world().matrix())
    with pytest.raises(ValueError, match="takes 4 parameters"):
        colmap.with_camera(model, "SIMPLE_RADIAL", params[:3])


def _spread(model) -> np.ndarray:
    fit = colmap.principal_point_fit(model, refine_focal=True, refine_extra=True)
    search = principal_point._Search(model, fit, 8.6, refine_focal=True, refine_extra=True)
    at = principal_point._rounded(fit.shift_px)
    search.images(at)
    return search.spread(at, np.array([True, True]), np.array(fit.sigma_px))


def test_the_images_spread_is_one_for_independent_noise_and_wider_where_a_track_shares_its_error():
    """The cluster-robust variance by track over the curvature's: about 1 where every
    observation's error is its own (pycolmap's 0.5 px noise: 1.03-1.06 measured), clearly above
    where the observations of one point share an offset as large again (a patch's bias seen
    alike from every view: 1.34-1.55), which the curvature counts as independent."""
    _, model = _offset_scene(20, 800, 3)
    independent = _spread(model)
    assert np.all((independent >= 1.0) & (independent < 1.2)), independent
    rng = np.random.default_rng(3)
    offsets = {pid: rng.normal(0.0, 0.5, 2) for pid in sorted(model.points3D)}
    for image_id in model.reg_image_ids():
        for p in model.image(image_id).points2D:
            if p.has_point3D():
                p.xy = p.xy + offsets[p.point3D_id]
    colmap.bundle_adjust(model, refine_focal=True, refine_extra=True)
    shared = _spread(model)
    assert np.all(shared > 1.25), shared


def test_the_prior_is_what_the_calibrated_cameras_predict_for_a_new_one():
    """The calibrated offsets' root mean square, widened to the standard deviation of the
    Student-t predictive of as many samples (sqrt(nu / (nu - 2))): a scale known from eight
    coordinates is itself uncertain."""
    fractions = principal_point._offset_fractions()
    nu = len(fractions)
    assert principal_point.PRIOR_DOF == nu == 8
    rms = math.sqrt(sum(v * v for v in fractions) / nu)
    assert 0.010 < rms < 0.017
    assert principal_point.prior_sigma_px(640, 480) == pytest.approx(640 * rms * math.sqrt(nu / (nu - 2)), rel=1e-12)
    draws = np.random.default_rng(5).standard_t(nu, size=400_000) * rms
    assert principal_point.prior_sigma_px(1, 1) == pytest.approx(float(np.std(draws)), rel=0.01)
