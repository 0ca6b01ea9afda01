"""The robot's systematic errors from a lab's references (calibration/references.py), measured on the twin
(calibration/twin_references.py): each procedure fixes what it sees and nothing else, all four recover the
profile's errors, and a calibration against the corrected poses measures the truth, not the robot."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.calibration.references import (
    ReferenceMeasurements,
    corrected_poses,
    fit_robot_errors,
    referenced_geometries,
)
from stringpose.calibration.robot_errors import ROBOT_PARAMETERS, robot_parameters_of
from stringpose.calibration.twin_references import LabPlan, measure_references
from stringpose.rig.errors import PAPER_BUDGET

E = PAPER_BUDGET
PROFILE = dict(zip(ROBOT_PARAMETERS, robot_parameters_of(E).tolist(), strict=True))
GROUPS = {
    "pivot": ["dx_mm", "dy_mm", "dz_mm"],
    "seat": ["Ex_mm", "Ey_mm", "Ez_mm", "Eaz_deg", "Eay_deg", "Eax_deg"],
    "length_standard": ["k_t"],
    "angle_standard": ["k_r", "a_rx", "a_ry"],
}


def _fit(procedures, seed=0):
    refs = measure_references(E, np.random.default_rng(seed), LabPlan(procedures=tuple(procedures)))
    return fit_robot_errors(refs)


def test_all_four_recover_the_profiles_robot_errors_within_their_standard_errors():
    fit = _fit(GROUPS)
    assert fit.not_determined == [] and fit.procedures == tuple(GROUPS)
    for name, truth in PROFILE.items():
        se = fit.std_errors[name]
        assert se is not None and se > 0
        assert abs(fit.value(name) - truth) < 4 * se, (name, fit.value(name), truth, se)
    assert 0.3 < fit.chi2_per_dof < 3.0


def test_the_seats_standard_errors_carry_the_mounts_inspection_tolerance():
    """The mount's true pose is off its certificate by one error for all seatings: more seatings average the robot's
    noise, not that. With a coarse inspection (0.05 mm, 0.02 deg) and 100 seatings the scatter alone would put E's
    SE at about 0.004 mm / 0.003 deg against a true spread of 0.03 mm / 0.012 deg; over seeds the errors of E
    in units of its SE have an RMS near 1 (seeded: 12 twins, 6 components each)."""
    plan = LabPlan(procedures=("seat",), n_seatings=100, seat_tolerance_mm=0.05, seat_tolerance_deg=0.02)
    z = []
    for seed in range(12):
        fit = fit_robot_errors(measure_references(E, np.random.default_rng(100 + seed), plan))
        z += [(fit.value(n) - PROFILE[n]) / fit.std_errors[n] for n in GROUPS["seat"]]
    se_mm = fit.std_errors["Ex_mm"]
    assert 0.025 < se_mm < 0.04  # the inspection's 0.05 / sqrt(3) per axis, with the mean noise beside it
    assert 0.6 < float(np.sqrt(np.mean(np.square(z)))) < 1.5


@pytest.mark.parametrize("procedure", list(GROUPS))
def test_each_procedure_fixes_only_what_it_sees(procedure):
    fit = _fit([procedure])
    assert sorted(set(ROBOT_PARAMETERS) - set(fit.not_determined)) == sorted(GROUPS[procedure])
    for name in fit.not_determined:
        assert fit.value(name) == 0.0 and fit.std_errors[name] is None


def test_corrected_poses_are_the_true_ones_up_to_the_robots_noise():
    from stringpose.calibration.plans import calibration_plan

    X = calibration_plan(0).poses[:200]
    Y = E.reported_poses(X, np.random.default_rng(5))
    fit = _fit(GROUPS)
    before = np.sqrt(np.mean(np.sum((Y[:, 0:3] - X[:, 0:3]) ** 2, axis=1)))
    after = np.sqrt(np.mean(np.sum((corrected_poses(Y, fit)[:, 0:3] - X[:, 0:3]) ** 2, axis=1)))
    assert before > 0.5 and after < 0.1  # the profile's 0.06 mm noise, and what the references leave


def test_a_calibration_against_the_corrected_poses_measures_the_truth():
    """paper+scale against the robot absorbs the robot's translation scale (a gauge freedom): its geometry is the
    robot's, 7.5 % large; against the corrected poses the per-leg scales are the encoders' own."""
    from stringpose.calibration.models import fit_model
    from stringpose.calibration.plans import calibration_plan
    from stringpose.config import designed_geometry, published_calibration
    from stringpose.rig.model import RigModel

    rig = RigModel(published_calibration(), errors=E.replace(exit_guide_radius_mm=0.0), seed=0)
    X = calibration_plan(0).poses
    L, Y = rig.measured_raw_lengths_mm(X), rig.robot_measured_pose(X)
    fit = _fit(GROUPS)
    k_true = 1.0 / (1.0 + np.asarray(E.encoder_scale_error))
    robot = fit_model("paper+scale", L, Y, designed_geometry()).geometry
    ref = referenced_geometries(L, Y, designed_geometry(), fit, models=("paper+scale",))["paper+scale+refs"]
    assert np.abs(ref.length_scale - k_true).max() < 0.003
    assert np.abs(robot.length_scale - k_true).max() > 0.03
    # the attachment points too: in the ring's frame (to their standard errors, ~0.1 mm), not the robot's scaled one
    truth = published_calibration().base_mm
    assert np.abs(ref.base_mm - truth).max() < 0.5 and np.abs(robot.base_mm - truth).max() > 3.0


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="no reference"):
        fit_robot_errors(ReferenceMeasurements(robot_noise_mm=0.1, robot_noise_deg=0.02))
    with pytest.raises(ValueError, match="go together"):
        ReferenceMeasurements(robot_noise_mm=0.1, robot_noise_deg=0.02, seat_reports=np.zeros((3, 6)))
    with pytest.raises(ValueError, match="length_mm"):
        ReferenceMeasurements(
            robot_noise_mm=0.1, robot_noise_deg=0.02, length_reports=np.zeros((2, 2, 6)), length_mm=[20.0]
        )
    with pytest.raises(ValueError, match="pivot_reports"):
        ReferenceMeasurements(robot_noise_mm=0.1, robot_noise_deg=0.02, pivot_reports=np.full((4, 6), np.nan))
    with pytest.raises(ValueError, match="> 0"):
        ReferenceMeasurements(robot_noise_mm=0.0, robot_noise_deg=0.02)
