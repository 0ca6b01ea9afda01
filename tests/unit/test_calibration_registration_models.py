"""Fixed-attachment calibration models (calibration/registration_models.py): with B_i and H_i known, the robot's
registration (6), its TCP offset (3) and the per-leg scales are each recovered within 3 standard errors on
synthetic data; held-out selection picks the model the data was made with, with and without each source; a model
the poses cannot determine is refused naming the weak direction; and the geometry handed to the core (the fit
folded into the attachment points) gives, through the core's own kernel, the pose the robot reports."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stringpose.calibration.gauss_newton import CalibrationInputError, GaussNewtonOptions
from stringpose.calibration.models import MODELS, fit_model, n_parameters, select_model
from stringpose.calibration.plans import calibration_plan
from stringpose.calibration.registration_models import fixed_attachment_models, model_terms
from stringpose.config import published_calibration
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.pacer import Tick
from stringpose.kinematics.geometry import Geometry
from stringpose.rig.errors import RigErrorModel
from stringpose.rig.model import RigModel
from stringpose_client.messages import decode_pose
from tests.support.block import Block

TRUTH = published_calibration()  # the attachment points, known from an earlier calibration
REGISTRATION_MM = (0.8, -0.5, 0.3)
REGISTRATION_DEG = (0.3, -0.2, 0.4)
TCP_MM = (3.0, -2.0, 4.0)
SCALES = (0.03, -0.02, 0.01, 0.04, -0.03, 0.02)


def _errors(terms: tuple[str, ...]) -> RigErrorModel:
    e = RigErrorModel()
    if "registration" in terms:
        e = e.replace(registration_error_mm=REGISTRATION_MM, registration_error_deg=REGISTRATION_DEG)
    if "tcp" in terms:
        e = e.replace(tcp_offset_mm=TCP_MM)
    if "scale" in terms:
        e = e.replace(encoder_scale_error=SCALES)
    return e


def _data(terms: tuple[str, ...], seed: int):
    plan = calibration_plan(seed)
    rig = RigModel(TRUTH, errors=_errors(terms), seed=seed + 200)
    return rig.measured_raw_lengths_mm(plan.poses), rig.robot_measured_pose(plan.poses)


def test_the_family_and_its_names():
    models = fixed_attachment_models()
    assert len(models) == 8 and models[0] == "offsets" and models[-1] == "offsets+registration+tcp+scale"
    assert [n_parameters(m) for m in models] == sorted(n_parameters(m) for m in models)
    assert n_parameters("offsets+registration+tcp+scale") == 6 + 3 + 6 + 6
    assert model_terms("offsets+scale+tcp") is None  # out of canonical order
    assert model_terms("offsets+tcp+tcp") is None and model_terms("paper+tcp") is None
    with pytest.raises(CalibrationInputError, match="unknown calibration model"):
        fit_model("offsets+tilt", *_data((), 0), TRUTH)


@pytest.mark.parametrize("seed", [0, 1])
def test_each_source_is_recovered_within_3_se(seed):
    L, X = _data(("registration", "tcp", "scale"), seed)
    fit = fit_model("offsets+registration+tcp+scale", L, X, TRUTH)
    assert fit.converged
    truth = np.r_[REGISTRATION_MM, REGISTRATION_DEG, TCP_MM, TRUTH.dl_mm, 1.0 / (1.0 + np.array(SCALES))]
    z = (fit.params - truth) / fit.std_errors
    assert np.abs(z).max() < 3.0, dict(zip(fit.parameter_names, np.round(z, 2), strict=True))
    # the standard errors are physically small: the fit pins each source, it does not merely allow it
    assert max(fit.std_error(n) for n in ("Ex_mm", "Ey_mm", "Ez_mm")) < 0.05
    assert max(fit.std_error(n) for n in ("Eaz_deg", "Eay_deg", "Eax_deg")) < 0.02
    assert max(fit.std_error(n) for n in ("dx_mm", "dy_mm", "dz_mm")) < 0.15
    assert fit.length_scale.max() > 1.0 > fit.length_scale.min()
    d = json.loads(json.dumps(fit.to_dict()))
    assert d["registration_error"]["euler_zyx_deg"] == pytest.approx(list(fit.registration_mm_deg[1]))
    assert np.asarray(d["correlation"]).shape == (21, 21) and d["condition_number"] > 1


CASES = [
    ((), "offsets"),
    (("registration",), "offsets+registration"),
    (("tcp",), "offsets+tcp"),
    (("scale",), "offsets+scale"),
    (("registration", "tcp"), "offsets+registration+tcp"),
    (("registration", "scale"), "offsets+registration+scale"),
    (("tcp", "scale"), "offsets+tcp+scale"),
    (("registration", "tcp", "scale"), "offsets+registration+tcp+scale"),
]


@pytest.mark.parametrize("terms, expected", CASES)
def test_selection_picks_the_model_the_data_was_made_with(terms, expected):
    """Every source with and without each other one; the candidates include the paper's free-attachment models,
    which absorb a registration and a TCP offset into B_i, H_i but pay 42 or 48 parameters for it."""
    L, X = _data(terms, 3)
    sel = select_model(L, X, TRUTH, models=MODELS, seed=3)
    assert sel.chosen == expected, sel.reason
    assert not sel.refused
    assert set(sel.scores) == set(MODELS)
    if terms:  # the model without the sources is clearly worse on the held-out poses
        assert sel.scores["offsets"].heldout_rms_mm > 1.5 * sel.scores[expected].heldout_rms_mm


def test_an_undetermined_model_is_refused_naming_the_weak_direction():
    L, X = _data(("tcp",), 0)
    with pytest.raises(CalibrationInputError, match=r"weak direction is .*(d[xyz]_mm|E|dL|k)"):
        fit_model("offsets+registration+tcp+scale", L, X, TRUTH, GaussNewtonOptions(max_condition=5.0))


def test_in_a_selection_a_refused_model_is_reported_and_the_others_compete():
    L, X = _data(("tcp",), 0)
    opts = GaussNewtonOptions(max_condition=12.0)  # the larger models' condition numbers exceed this here
    sel = select_model(L, X, TRUTH, models=("offsets", "offsets+tcp", "offsets+registration+tcp+scale"), options=opts)
    assert (
        "offsets+registration+tcp+scale" in sel.refused
        and "weak direction" in sel.refused["offsets+registration+tcp+scale"]
    )
    assert sel.chosen == "offsets+tcp"
    assert "offsets+registration+tcp+scale" in json.loads(json.dumps(sel.to_dict()))["refused"]


def _core_pose(geometry, counts):
    acq = Acquisition(ActiveCalibration.from_geometry("cal", geometry), Limits(), [0] * 6, period_ns=1_000_000)
    acq.board_identified = True
    out = None
    for k in range(1, 4):
        t = k * 1_000_000
        out = decode_pose(acq.sample_from_block(Tick(k, t, t, 0), Block(counts, t + 100_000, True, None, 0)))
    return out


def test_the_core_with_the_folded_calibration_reports_the_robots_pose():
    """What the core gets is attachment points, offsets and scales only: E and d folded into B_i and H_i. A pose
    the core computes from it matches the robot's report (without its noise) of the true pose, and the unfolded
    attachment points give the true pose itself."""
    terms = ("registration", "tcp", "scale")
    errors = _errors(terms)
    L, X = _data(terms, 0)
    fit = fit_model("offsets+registration+tcp+scale", L, X, TRUTH)
    geometry = fit.geometry
    assert geometry.has_length_scale
    assert np.abs(geometry.helmet_mm - (TRUTH.helmet_mm - np.array(TCP_MM))).max() < 0.5
    unfolded = Geometry(TRUTH.base_mm, TRUTH.helmet_mm, fit.dl_mm, name="unfolded", length_scale=fit.length_scale)
    rig = RigModel(TRUTH, errors=errors, seed=9)
    rng = np.random.default_rng(4)
    for _ in range(5):
        pose = np.r_[rng.uniform(-8, 8, 3), np.radians(rng.uniform(-6, 6, 3))]
        counts = rig.abs_counts_from_raw_mm(rig.true_raw_lengths_mm(pose), noisy=False)
        s = _core_pose(geometry, counts)
        assert s.valid
        got = np.array(list(s.pos_mm) + list(s.euler_zyx_rad))
        want = errors.systematic_reported_poses(pose)
        assert np.linalg.norm(got[:3] - want[:3]) < 0.05
        assert np.degrees(np.abs(got[3:] - want[3:])).max() < 0.02
        # the robot's report differs visibly from the true pose here (so the match above is not trivial) ...
        assert np.linalg.norm(want[:3] - pose[:3]) > 0.3 or np.degrees(np.abs(want[3:] - pose[3:])).max() > 0.1
        # ... and the unfolded attachment points with the fitted offsets and scales give the true pose
        t = _core_pose(unfolded, counts)
        true_got = np.array(list(t.pos_mm) + list(t.euler_zyx_rad))
        assert t.valid and np.linalg.norm(true_got[:3] - pose[:3]) < 0.05
        assert np.degrees(np.abs(true_got[3:] - pose[3:])).max() < 0.02
    assert math.isfinite(fit.condition_number)
