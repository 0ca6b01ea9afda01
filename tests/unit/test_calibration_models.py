"""Calibration models (calibration/models.py): the paper's model is exactly the per-leg Gauss-Newton, the per-leg
length scale is recovered within 3 standard errors on synthetic data, and held-out selection picks the model the
data was made with, with and without the scale error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stringpose.calibration.gauss_newton import CalibrationInputError, GaussNewtonOptions, calibrate
from stringpose.calibration.models import fit_model, select_model
from stringpose.calibration.plans import calibration_plan
from stringpose.config import designed_geometry, published_calibration
from stringpose.rig.errors import RigErrorModel
from stringpose.rig.model import RigModel

TRUTH = published_calibration()
NOMINAL = designed_geometry()
SCALES = (0.03, -0.02, 0.01, 0.04, -0.03, 0.02)


def _data(scale: tuple[float, ...], seed: int):
    plan = calibration_plan(seed)
    rig = RigModel(TRUTH, errors=RigErrorModel(encoder_scale_error=scale), seed=seed + 100)
    return rig.measured_raw_lengths_mm(plan.poses), rig.robot_measured_pose(plan.poses)


def test_paper_model_is_the_per_leg_gauss_newton():
    L, X = _data((0.0,) * 6, 0)
    fit, ref = fit_model("paper", L, X, NOMINAL), calibrate(L, X, NOMINAL)
    np.testing.assert_allclose(fit.params, ref.params, atol=1e-9)
    np.testing.assert_allclose(fit.std_errors, ref.std_errors, rtol=1e-9)
    np.testing.assert_array_equal(fit.length_scale, np.ones(6))


@pytest.mark.parametrize("seed", [0, 1])
def test_length_scale_and_geometry_recovered_within_3_se(seed):
    L, X = _data(SCALES, seed)
    fit = fit_model("paper+scale", L, X, NOMINAL)
    assert fit.converged
    k_true = 1.0 / (1.0 + np.array(SCALES))
    z_k = (fit.length_scale - k_true) / fit.std_errors[:, 7]
    assert np.abs(z_k).max() < 3.0
    truth7 = TRUTH.params
    z = (fit.params[:, 0:7] - truth7) / fit.std_errors[:, 0:7]
    assert np.abs(z).max() < 3.5  # 42 parameters: a 3.5 SE bound on the largest
    assert fit.std_errors[:, 7].max() < 0.002  # the scale is pinned to better than 0.2 %
    # the paper's model cannot absorb it: its residual is several times the scale model's
    assert fit_model("paper", L, X, NOMINAL).residual_rms_mm.mean() > 2.0 * fit.residual_rms_mm.mean()


@pytest.mark.parametrize("scale, expected", [((0.0,) * 6, "paper"), (SCALES, "paper+scale")])
@pytest.mark.parametrize("seed", [0, 1])
def test_selection_picks_the_model_the_data_was_made_with(scale, expected, seed):
    L, X = _data(scale, seed)
    sel = select_model(L, X, NOMINAL, seed=seed)
    assert sel.chosen == expected, sel.reason
    d = json.loads(json.dumps(sel.to_dict()))
    assert set(d["models"]) == {"paper", "paper+scale"}
    for m in d["models"].values():
        assert m["heldout_rms_mm"] > 0 and len(m["std_errors"]) == 6 and len(m["correlation"][0]) in (7, 8)
    assert sel.n_train + sel.n_heldout == L.shape[0]


def test_one_scale_is_recovered_and_selected_alone():
    """A single encoder off by 2 %: the scale model finds that one, the others stay at 1 within 3 SE."""
    s = (0.0, 0.0, 0.0, 0.0, 0.02, 0.0)
    L, X = _data(s, 3)
    sel = select_model(L, X, NOMINAL, seed=3)
    assert sel.chosen == "paper+scale"
    fit = sel.scores["paper+scale"].fit
    z = (fit.length_scale - 1.0 / (1.0 + np.array(s))) / fit.std_errors[:, 7]
    assert np.abs(z).max() < 3.0


def test_undetermined_parameters_are_refused_with_the_weak_direction_named():
    L, X = _data(SCALES, 0)
    with pytest.raises(CalibrationInputError, match=r"weak direction is .*(dL|k|B|H)"):
        fit_model("paper+scale", L, X, NOMINAL, GaussNewtonOptions(max_condition=50.0))


def test_unknown_models_are_refused():
    L, X = _data((0.0,) * 6, 0)
    with pytest.raises(CalibrationInputError, match="registration"):
        fit_model("paper+registration", L, X, NOMINAL)
    with pytest.raises(CalibrationInputError, match="at least one"):
        select_model(L, X, NOMINAL, models=())
