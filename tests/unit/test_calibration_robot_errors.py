"""What the calibration data determine of the robot's systematic errors (calibration/robot_errors.py): the inverse
of the error model's report chain, the gauge freedoms (registration and TCP offset always, the translation scale
with a length scale per leg) and the rotation scale (its mean and its deviations by axis) determined."""

import numpy as np
import pytest

from stringpose.calibration.models import fit_model
from stringpose.calibration.plans import calibration_plan
from stringpose.calibration.robot_errors import (
    ROBOT_PARAMETERS,
    fit_rotation_scale,
    identifiability,
    robot_parameters_of,
    true_poses_from_reports,
)
from stringpose.config import designed_geometry, published_calibration
from stringpose.rig.errors import RigErrorModel
from stringpose.rig.model import RigModel

ROBOT = RigErrorModel(
    tcp_offset_mm=(3.0, -2.0, 4.0),
    robot_translation_scale_error=0.03,
    robot_rotation_scale_error=0.05,
    registration_error_mm=(0.8, -0.5, 0.3),
    registration_error_deg=(0.3, -0.2, 0.4),
    robot_noise_mm=0.02,
    robot_noise_deg=0.005,
)


def _params(e: RigErrorModel) -> np.ndarray:
    return robot_parameters_of(e)


def test_true_poses_invert_the_error_models_report():
    poses = calibration_plan(0).poses[::7]
    for robot in (ROBOT, ROBOT.replace(robot_rotation_axis_scale_error=(0.02, -0.005, -0.015))):
        reported = robot.systematic_reported_poses(poses)
        assert np.abs(reported - poses).max() > 0.1
        back = true_poses_from_reports(reported, _params(robot))
        assert np.abs(back - poses).max() < 1e-9
    # the rotation scale by axis is in the report: without it the inverse misses the rotations
    axes = ROBOT.replace(robot_rotation_axis_scale_error=(0.02, -0.005, -0.015))
    off = true_poses_from_reports(axes.systematic_reported_poses(poses), _params(ROBOT))
    assert np.abs(off[:, 3:] - poses[:, 3:]).max() > 1e-5
    assert np.allclose(true_poses_from_reports(poses, np.zeros(len(ROBOT_PARAMETERS))), poses, atol=1e-12)


@pytest.fixture(scope="module")
def data():
    rig = RigModel(published_calibration(), errors=ROBOT, seed=0)
    poses = calibration_plan(0).poses[::2]
    return rig.measured_raw_lengths_mm(poses), rig.robot_measured_pose(poses)


def test_gauge_freedoms_with_and_without_a_length_scale(data):
    L, Y = data
    nominal = designed_geometry()
    with_k = identifiability(L, Y, fit_model("paper+scale", L, Y, nominal).geometry, with_length_scale=True)
    reg_tcp = [n for n in ROBOT_PARAMETERS if n.startswith(("E", "d"))]
    assert with_k.gauge_parameters == reg_tcp + ["k_t"]
    assert with_k.gauge_dimension == 10
    assert with_k.residual_scale_mismatch < 1e-5  # the common scale moves the residuals by exactly themselves
    assert with_k.std_errors["k_r"] is not None and 0 < with_k.std_errors["k_r"] < 0.05
    assert all(with_k.std_errors[n] is None for n in reg_tcp + ["k_t"])
    without_k = identifiability(L, Y, fit_model("paper", L, Y, nominal).geometry, with_length_scale=False)
    assert without_k.gauge_parameters == reg_tcp and without_k.gauge_dimension == 9
    assert without_k.std_errors["k_t"] is not None and without_k.std_errors["k_t"] < 0.01
    d = with_k.to_dict()
    # the rotation scale's deviations by axis are no gauge freedom either (no rig parameter follows them)
    assert d["determined"] == ["k_r", "a_rx", "a_ry"] and len(d["gauge_directions"]) == 10
    assert all(0 < with_k.std_errors[n] < 0.05 for n in ("a_rx", "a_ry"))


def test_the_rotation_scale_is_recovered_where_nothing_else_biases_it(data):
    """No length errors, no exit guide: k_r comes back within 3 SE of the robot's 5 %."""
    L, Y = data
    nominal = designed_geometry()
    fit = fit_rotation_scale(L, Y, nominal, model="paper+scale")
    se = identifiability(L, Y, fit.fit.geometry, with_length_scale=True).std_errors["k_r"]
    assert abs(fit.k_r - ROBOT.robot_rotation_scale_error) < 3 * se
    assert fit.cost_mm2 < fit.cost_at_zero_mm2
