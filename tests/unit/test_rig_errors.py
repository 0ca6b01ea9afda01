"""The rig error model (rig/errors.py): each source does what its docstring says, in its unit, and the ideal
profile is exactly the rig model as it was (quantization and robot noise only)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.config import published_calibration
from stringpose.kinematics.ik import lengths_from_pose
from stringpose.kinematics.pose import pose_from_transform, transform_from_pose
from stringpose.kinematics.rotations import matrix_from_euler_zyx, matrix_from_rotvec
from stringpose.rig.errors import IDEAL, PAPER_BUDGET, PROFILES, RigErrorModel, error_profile
from stringpose.rig.model import RigModel

G = published_calibration()


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-10, 10, (n, 3)), np.radians(rng.uniform(-8, 8, (n, 3)))], axis=1)


def _quiet(**kw) -> RigErrorModel:
    return RigErrorModel(robot_noise_mm=0.0, robot_noise_deg=0.0, **kw)


def test_ideal_profile_is_the_old_rig_model_draw_for_draw():
    """Same lengths, and the same robot noise from the same seed, as the rig model without an error model
    (the formula it had: translation noise then rotation noise, left-multiplied)."""
    x = _poses(50, 1)
    old = RigModel(G, robot_error_mm=0.1, robot_error_rad=math.radians(0.02), seed=7)
    new = RigModel(G, errors=IDEAL, seed=7)
    np.testing.assert_array_equal(old.measured_raw_lengths_mm(x), new.measured_raw_lengths_mm(x))
    rng = np.random.default_rng(7)
    T = transform_from_pose(x)
    dt = rng.normal(0.0, 0.1 / math.sqrt(3.0), (50, 3))
    dr = rng.normal(0.0, math.radians(0.02) / math.sqrt(3.0), (50, 3))
    T[:, :3, 3] += dt
    T[:, :3, :3] = np.einsum("nij,njk->nik", matrix_from_rotvec(dr), T[:, :3, :3])
    np.testing.assert_allclose(new.robot_measured_pose(x), pose_from_transform(T), atol=1e-12)


def test_encoder_scale_multiplies_the_reading():
    s = (0.03, -0.02, 0.0, 0.01, 0.05, -0.04)
    x = _poses(20, 2)
    rig = RigModel(G, errors=_quiet(encoder_scale_error=s))
    expected = (lengths_from_pose(x, G) - G.dl_mm) * (1.0 + np.array(s))
    np.testing.assert_allclose(rig.true_raw_lengths_mm(x), expected, atol=1e-9)


def test_exit_guide_adds_radius_times_turn_angle():
    r = 4.0
    rig = RigModel(G, errors=_quiet(exit_guide_radius_mm=r))
    nominal = np.zeros(6)
    np.testing.assert_allclose(rig.true_raw_lengths_mm(nominal), lengths_from_pose(nominal, G) - G.dl_mm, atol=1e-9)
    x = _poses(20, 3)
    R = matrix_from_euler_zyx(x[:, 3:6])
    P = np.einsum("nab,ib->nia", R, G.helmet_mm) + x[:, None, 0:3] - G.base_mm
    u0 = (G.helmet_mm - G.base_mm) / np.linalg.norm(G.helmet_mm - G.base_mm, axis=1, keepdims=True)
    u = P / np.linalg.norm(P, axis=-1, keepdims=True)
    phi = np.arccos(np.clip(np.einsum("nia,ia->ni", u, u0), -1, 1))
    assert phi.max() > 0.05  # the poses do turn the strings
    np.testing.assert_allclose(rig.true_raw_lengths_mm(x) - (lengths_from_pose(x, G) - G.dl_mm), r * phi, atol=1e-9)


def test_tcp_offset_turns_rotation_into_translation():
    d = np.array([3.0, -2.0, 10.0])
    rig = RigModel(G, errors=_quiet(tcp_offset_mm=tuple(d)))
    x = np.array([0.0, 0.0, 0.0, math.radians(5), math.radians(-3), math.radians(2)])
    rep = rig.robot_measured_pose(x)
    R = matrix_from_euler_zyx(x[3:6])
    np.testing.assert_allclose(rep[0:3], (R - np.eye(3)) @ d, atol=1e-9)
    np.testing.assert_allclose(rep[3:6], x[3:6], atol=1e-12)
    # a pure translation reads as itself, and the nominal pose as zero (registration read there)
    t = np.array([4.0, -5.0, 6.0, 0, 0, 0])
    np.testing.assert_allclose(rig.robot_measured_pose(t), t, atol=1e-12)


def test_robot_scale_errors_scale_the_reported_displacement():
    rig = RigModel(G, errors=_quiet(robot_translation_scale_error=0.02, robot_rotation_scale_error=-0.01))
    x = np.array([5.0, -3.0, 8.0, 0.0, math.radians(6.0), 0.0])
    rep = rig.robot_measured_pose(x)
    np.testing.assert_allclose(rep[0:3], 1.02 * x[0:3], atol=1e-9)
    np.testing.assert_allclose(rep[3:6], 0.99 * x[3:6], atol=1e-9)


def test_the_rotation_scale_by_axis_scales_each_axis_about_the_mean():
    e = _quiet(robot_rotation_scale_error=0.01, robot_rotation_axis_scale_error=(0.02, -0.005, -0.015))
    rig = RigModel(G, errors=e)
    for axis, k in zip(np.eye(3), (1.03, 1.005, 0.995), strict=True):
        R = matrix_from_rotvec(math.radians(5.0) * axis)
        T = np.eye(4)
        T[:3, :3] = R
        rep = transform_from_pose(rig.robot_measured_pose(pose_from_transform(T)))
        np.testing.assert_allclose(rep[:3, :3], matrix_from_rotvec(k * math.radians(5.0) * axis), atol=1e-12)
        np.testing.assert_allclose(rep[:3, 3], 0.0, atol=1e-12)
    assert e.has_robot_errors and _quiet(robot_rotation_axis_scale_error=(0.01, 0.0, -0.01)).has_robot_errors
    with pytest.raises(ValueError, match="sum to 0"):
        _quiet(robot_rotation_axis_scale_error=(0.01, 0.0, 0.0))
    with pytest.raises(ValueError, match="3 values"):
        _quiet(robot_rotation_axis_scale_error=(0.01, -0.01))


def test_registration_error_is_a_fixed_transform_on_the_left():
    rig = RigModel(G, errors=_quiet(registration_error_mm=(1.0, 2.0, -0.5), registration_error_deg=(0.5, 0, 0)))
    rep = rig.robot_measured_pose(np.zeros(6))
    np.testing.assert_allclose(rep, [1.0, 2.0, -0.5, math.radians(0.5), 0, 0], atol=1e-12)


def test_noise_draws_do_not_depend_on_the_values():
    """The same seed gives the same standard normal draws whatever the magnitudes (what makes a fit smooth)."""
    x = _poses(10, 4)
    a = RigModel(G, errors=RigErrorModel(robot_noise_mm=0.1, robot_noise_deg=0.0), seed=3).robot_measured_pose(x)
    b = RigModel(G, errors=RigErrorModel(robot_noise_mm=0.2, robot_noise_deg=0.0), seed=3).robot_measured_pose(x)
    np.testing.assert_allclose(b[:, 0:3] - x[:, 0:3], 2.0 * (a[:, 0:3] - x[:, 0:3]), atol=1e-12)


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"encoder_scale_error": (0.0,) * 5}, "6 values"),
        ({"tcp_offset_mm": (0.0, 0.0)}, "3 values"),
        ({"exit_guide_radius_mm": -1.0}, ">= 0"),
        ({"robot_noise_mm": math.nan}, "finite"),
        ({"encoder_scale_error": (0.6, 0, 0, 0, 0, 0)}, "50 %"),
    ],
)
def test_bad_values_are_refused(kw, needle):
    with pytest.raises(ValueError, match=needle):
        RigErrorModel(**kw)


def test_profiles_by_name():
    assert set(PROFILES) == {"ideal", "paper-budget"}
    assert error_profile("ideal") is IDEAL and error_profile("paper-budget") is PAPER_BUDGET
    with pytest.raises(ValueError, match="known: ideal, paper-budget"):
        error_profile("real-rig")
    assert PAPER_BUDGET.has_length_errors and not IDEAL.has_length_errors
