"""Per-leg Gauss-Newton calibration: recovery, uncertainty, identifiability diagnostics, refused inputs."""

import json
import math

import numpy as np
import pytest

from stringpose.calibration import (
    CalibrationInputError,
    calibrate,
    calibration_plan,
    holdout_split,
    leg_jacobians_from_params,
    leg_residuals_from_params,
    validate,
)
from stringpose.config import designed_geometry, published_calibration
from stringpose.kinematics import Geometry, matrix_from_euler_zyx, raw_lengths_from_pose
from stringpose.rig.model import RigModel

TRUTH = published_calibration()
DESIGNED = designed_geometry()
PLAN = calibration_plan(seed=0)


def test_noiseless_data_recovers_table_2_exactly():
    raw = raw_lengths_from_pose(PLAN.poses, TRUTH)
    r = calibrate(raw, PLAN.poses, DESIGNED)
    assert r.converged and r.n_poses == 738
    np.testing.assert_allclose(r.geometry.params, TRUTH.params, atol=1e-6, rtol=0)
    for leg in r.legs:
        assert 2 <= leg.iterations <= 6
        assert leg.residual_rms_mm < 1e-6
        assert leg.initial_params[6] == 0.0
        np.testing.assert_array_equal(leg.initial_params[:6], DESIGNED.params[leg.leg - 1, :6])


def test_fit_starts_from_dl_zero_whatever_the_initial_geometry_says():
    start = Geometry(DESIGNED.base_mm, DESIGNED.helmet_mm, np.full(6, 3.0))
    r = calibrate(raw_lengths_from_pose(PLAN.poses, TRUTH), PLAN.poses, start)
    assert all(leg.initial_params[6] == 0.0 for leg in r.legs)


def _noisy_fit(seed, sigma_mm=0.02):
    rng = np.random.default_rng(seed)
    raw = raw_lengths_from_pose(PLAN.poses, TRUTH) + rng.normal(0.0, sigma_mm, (PLAN.n_poses, 6))
    return calibrate(raw, PLAN.poses, DESIGNED)


def test_noisy_recovery_is_within_three_standard_errors():
    r = _noisy_fit(seed=1)
    assert r.converged
    z = (r.geometry.params - TRUTH.params) / r.std_errors
    assert np.all(np.abs(z) < 3.0), np.round(z, 2)
    # not trivially satisfied by huge standard errors: z is of order 1 and the errors are small
    assert 0.5 < math.sqrt(np.mean(z**2)) < 1.6
    assert np.all(r.std_errors < 0.2)
    for leg in r.legs:
        assert leg.sigma_mm == pytest.approx(0.02, rel=0.1)


def test_reported_standard_errors_match_the_scatter_of_repeated_fits():
    fits = [_noisy_fit(seed=100 + k) for k in range(40)]
    est = np.stack([f.geometry.params for f in fits])
    se = np.mean([f.std_errors for f in fits], axis=0)
    ratio = est.std(axis=0, ddof=1) / se
    # 40 fits: the sample sd is within about +-25 % of the true sd (2 sigma)
    assert np.all((ratio > 0.7) & (ratio < 1.35)), np.round(ratio, 2)


def test_paper_conditions_converge_in_three_to_four_iterations():
    rig = RigModel(TRUTH, robot_error_mm=0.1, seed=3)
    r = calibrate(rig.measured_raw_lengths_mm(PLAN.poses), rig.robot_measured_pose(PLAN.poses), DESIGNED)
    assert r.converged
    for leg in r.legs:
        assert 3 <= leg.iterations <= 5, leg.cost_history
        c = leg.cost_history
        assert leg.stop_reason == "cost_change" and abs(c[-1] - c[-2]) <= 1e-4 * c[-2]
        assert abs(c[-2] - c[-3]) > 1e-4 * c[-3]  # the rule did not fire one iteration earlier
    assert np.abs(r.geometry.params - TRUTH.params).max() < 1.0


def test_weakest_direction_is_b_and_h_moving_together():
    r = calibrate(raw_lengths_from_pose(PLAN.poses, TRUTH), PLAN.poses, DESIGNED)
    for leg in r.legs:
        v = leg.weakest_direction
        cos = v[0:3] @ v[3:6] / (np.linalg.norm(v[0:3]) * np.linalg.norm(v[3:6]))
        assert cos > 0.95
        assert 50 < leg.condition_number < 5000
        assert leg.singular_values.shape == (7,) and np.all(leg.singular_values > 0)
        np.testing.assert_allclose(np.diag(leg.correlation), 1.0)


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(2)
    idx = rng.choice(PLAN.n_poses, 40, replace=False)
    X = PLAN.poses[idx]
    R, t = matrix_from_euler_zyx(X[:, 3:]), X[:, :3]
    raw = raw_lengths_from_pose(X, TRUTH) + 0.3
    theta = DESIGNED.params.copy()
    J = leg_jacobians_from_params(theta, R, t)
    h = 1e-6
    for p in range(7):
        d = np.zeros((6, 7))
        d[:, p] = h
        fp, _ = leg_residuals_from_params(theta + d, raw, R, t)
        fm, _ = leg_residuals_from_params(theta - d, raw, R, t)
        np.testing.assert_allclose(J[:, :, p], (fp - fm) / (2 * h), atol=1e-7)


def test_result_serializes():
    r = _noisy_fit(seed=5)
    d = json.loads(json.dumps(r.to_dict()))
    assert len(d["legs"]) == 6 and d["converged"] is True
    leg = d["legs"][0]
    assert set(leg["std_errors"]) == {"B_mm", "H_mm", "dL_mm"} and "condition_number" in leg
    assert len(d["geometry"]["legs"]) == 6


def test_holdout_validation():
    rig = RigModel(TRUTH, robot_error_mm=0.05, seed=9)
    raw, poses = rig.measured_raw_lengths_mm(PLAN.poses), rig.robot_measured_pose(PLAN.poses)
    fit, held = holdout_split(PLAN.n_poses, 0.2, seed=1)
    assert len(set(fit) | set(held)) == PLAN.n_poses and not set(fit) & set(held)
    r = calibrate(raw[fit], poses[fit], DESIGNED)
    v_cal = validate(r.geometry, raw[held], poses[held])
    v_nom = validate(DESIGNED, raw[held], poses[held])
    assert v_cal.n == len(held) and v_cal.fk_converged == len(held)
    assert np.all(v_cal.residual_rms_mm < 0.1) and v_cal.translation_rms_mm < 0.2
    assert np.all(v_nom.residual_rms_mm > 1.0)  # the designed geometry misses by millimetres
    json.dumps(v_cal.to_dict())


# ---------------------------------------------------------------- refused inputs
def _good():
    return raw_lengths_from_pose(PLAN.poses, TRUTH), PLAN.poses.copy()


def test_refuses_too_few_poses():
    raw, poses = _good()
    with pytest.raises(CalibrationInputError, match=r"only 10 poses.*at least 21.*calibration plan"):
        calibrate(raw[:10], poses[:10], DESIGNED)


def test_refuses_mismatched_rows():
    raw, poses = _good()
    with pytest.raises(CalibrationInputError, match=r"738 rows but poses has 737"):
        calibrate(raw, poses[:-1], DESIGNED)


@pytest.mark.parametrize(
    ("raw_shape", "pose_shape", "match"),
    [
        ((738, 5), (738, 6), r"lengths_raw_mm must have shape \(n, 6\).*\(738, 5\)"),
        ((738, 6), (738, 7), r"poses must have shape \(n, 6\).*\(738, 7\)"),
        ((738 * 6,), (738, 6), r"lengths_raw_mm must have shape"),
    ],
)
def test_refuses_wrong_shapes(raw_shape, pose_shape, match):
    with pytest.raises(CalibrationInputError, match=match):
        calibrate(np.ones(raw_shape), np.zeros(pose_shape), DESIGNED)


def test_refuses_nan_and_says_where():
    raw, poses = _good()
    raw[17, 4] = np.nan
    with pytest.raises(CalibrationInputError, match=r"lengths_raw_mm\[17, 4\] is nan.*drop those samples"):
        calibrate(raw, poses, DESIGNED)
    raw, poses = _good()
    poses[3, 0] = np.inf
    with pytest.raises(CalibrationInputError, match=r"poses\[3, 0\] is inf"):
        calibrate(raw, poses, DESIGNED)


def test_refuses_poses_without_rotation():
    first = PLAN.pass_index == 0
    raw = raw_lengths_from_pose(PLAN.poses[first], TRUTH)
    with pytest.raises(CalibrationInputError, match=r"rotations differ by only 0 deg.*B_i and H_i"):
        calibrate(raw, PLAN.poses[first], DESIGNED)


def test_refuses_rotations_about_a_single_axis():
    poses = PLAN.poses.copy()
    poses[:, 4:] = 0.0  # only the z angle varies: the B/H shift along z stays free
    with pytest.raises(CalibrationInputError, match="rotations about all three axes"):
        calibrate(raw_lengths_from_pose(poses, TRUTH), poses, DESIGNED)


def test_refuses_poses_at_one_position():
    poses = PLAN.poses.copy()
    poses[:, :3] = 0.0
    with pytest.raises(CalibrationInputError, match=r"positions spread only 0 mm"):
        calibrate(raw_lengths_from_pose(poses, TRUTH), poses, DESIGNED)


def test_refuses_degrees():
    raw, poses = _good()
    poses[:, 3:] = np.degrees(poses[:, 3:]) * 10
    with pytest.raises(CalibrationInputError, match="radians"):
        calibrate(raw, poses, DESIGNED)


def test_refuses_lengths_that_do_not_fit_the_geometry():
    raw, poses = _good()
    with pytest.raises(CalibrationInputError, match=r"miss the poses by .* mm RMS.*units"):
        calibrate(raw * 1000.0, poses, DESIGNED)  # metres vs millimetres


def test_refuses_a_non_geometry():
    raw, poses = _good()
    with pytest.raises(CalibrationInputError, match="Geometry"):
        calibrate(raw, poses, DESIGNED.params)


def test_input_error_is_a_value_error():
    assert issubclass(CalibrationInputError, ValueError)
