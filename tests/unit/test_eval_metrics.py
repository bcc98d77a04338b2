"""d2p_eval metrics against hand-computed values, and the pose-error conventions."""

from __future__ import annotations

import numpy as np
import pytest

from d2p_eval import maa_steps, pose_auc, pose_error_deg, relative_pose, translation_angle_deg


def test_pose_auc_hand_computed():
    # errors 2, 4, 20 deg, threshold 10: recall points (0,0) (2,1/3) (4,2/3), carried to (10,2/3).
    # area = 0.5*2*(1/3) + 0.5*2*(1/3+2/3) + 6*(2/3) = 1/3 + 1 + 4 = 16/3; / 10 -> 53.33 %.
    assert pose_auc([4.0, 20.0, 2.0]) == pytest.approx(100 * 16 / 30)
    assert pose_auc([0.0, 0.0]) == pytest.approx(100.0)
    assert pose_auc([30.0, float("nan")]) == 0.0
    assert pose_auc([]) == 0.0


def test_maa_steps_hand_computed():
    # below 1..10 deg: 2 counts from T=3, 4 from T=5, 20 never -> (0+0+1+1+2*6)/ (10*3) ...
    fractions = [0, 0, 1 / 3, 1 / 3, 2 / 3, 2 / 3, 2 / 3, 2 / 3, 2 / 3, 2 / 3]
    assert maa_steps([4.0, 20.0, 2.0]) == pytest.approx(100 * np.mean(fractions))


def test_the_two_definitions_differ_on_the_same_errors():
    errors = np.linspace(0, 12, 50)
    assert abs(pose_auc(errors) - maa_steps(errors)) > 1.0


def test_relative_pose_and_signed_translation_error():
    rng = np.random.default_rng(0)
    R1, R2 = (np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2))
    R1, R2 = R1 * np.sign(np.linalg.det(R1)), R2 * np.sign(np.linalg.det(R2))
    t1, t2 = rng.normal(size=3), rng.normal(size=3)
    R, t = relative_pose(R1, t1, R2, t2)
    X = rng.normal(size=3)
    assert np.allclose(R @ (R1 @ X + t1) + t, R2 @ X + t2)
    assert pose_error_deg(R, t, R, t) == pytest.approx(0.0, abs=1e-6)
    assert translation_angle_deg(-t, t) == pytest.approx(180.0)
    assert translation_angle_deg(-t, t, fold_sign=True) == pytest.approx(0.0, abs=1e-6)
    assert pose_error_deg(None, None, R, t) == 180.0


def test_cli_prints_both_definitions(tmp_path):
    from typer.testing import CliRunner

    from d2p_eval.cli import app

    path = tmp_path / "pairs.csv"
    path.write_text("pair,pose_err_deg\na,4\nb,20\nc,2\n")
    result = CliRunner().invoke(app, ["maa", str(path)])
    assert result.exit_code == 0, result.output
    assert "53.33" in result.output and "IMC" in result.output
    bad = CliRunner().invoke(app, ["maa", str(tmp_path / "none.csv")])
    assert bad.exit_code == 2 and "no such file" in bad.output


def test_a_curves_number_is_the_tables_mean_over_scenes_not_the_pooled_pairs():
    """Issue 40 item 4: the figure's legend gives the paper's mAA (the mean of each scene's AUC),
    the number of the tables; the curve itself pools every scene's pairs."""
    from d2p_eval.metrics import pose_auc
    from d2p_eval.plots import _cdf

    class Axes:
        def step(self, x, y, **kwargs):
            self.x, self.label = x, kwargs["label"]

    errors = {"a": [0.5] * 30, "b": [8.0, 40.0]}  # 30 good pairs in one scene, 2 poor ones in another
    ax = Axes()
    _cdf(ax, errors, "H", {})
    mean_over_scenes = (pose_auc(errors["a"]) + pose_auc(errors["b"])) / 2
    pooled = pose_auc(errors["a"] + errors["b"])
    assert ax.label == f"H  {mean_over_scenes:.1f}" and abs(mean_over_scenes - pooled) > 5
    assert len(ax.x) == 33  # every pair of both scenes on the curve
