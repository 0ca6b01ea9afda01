"""Rotation conversions: Euler ZYX, quaternions, rotation vectors (log/exp), incl. gimbal lock and angles near pi."""

import math

import numpy as np
import pytest

from stringpose.kinematics import rotations as rot


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.fixture
def rng():
    return np.random.default_rng(20240611)


def _random_euler(rng, n):
    return np.stack(
        [
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(-math.pi / 2, math.pi / 2, n),
            rng.uniform(-math.pi, math.pi, n),
        ],
        axis=-1,
    )


def test_euler_zyx_is_intrinsic_z_then_y_then_x():
    a = np.array([0.3, -0.7, 1.1])
    np.testing.assert_allclose(rot.matrix_from_euler_zyx(a), _rz(0.3) @ _ry(-0.7) @ _rx(1.1), atol=1e-15)


def test_the_scalar_form_plain_and_compiled_is_the_vectorized_one(rng):
    """matrix_from_euler_zyx_scalar in Python and compiled (fk.rotation_zyx): the same bits; matrix_from_euler_zyx's
    matrix (numpy's cos and sin may differ from math's in the last bit)."""
    from numba import njit

    from stringpose.kinematics.fk import rotation_zyx

    compiled = njit(lambda az, ay, ax: rotation_zyx(az, ay, ax))
    for e in _random_euler(rng, 200):
        plain = np.array(rot.matrix_from_euler_zyx_scalar(*map(float, e)))
        assert np.array_equal(np.array(compiled(*map(float, e))), plain)
        np.testing.assert_allclose(plain, rot.matrix_from_euler_zyx(e), rtol=0, atol=1e-15)


def test_euler_round_trip(rng):
    e = _random_euler(rng, 2000)
    R = rot.matrix_from_euler_zyx(e)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    np.testing.assert_allclose(rot.euler_zyx_from_matrix(R), e, atol=1e-9)


@pytest.mark.parametrize(
    "a_y", [math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-7, -math.pi / 2 + 1e-7, math.pi / 2 - 1e-11]
)
def test_euler_near_gimbal_lock_reproduces_the_matrix(a_y):
    # At the lock the angles are not unique; the matrix must still come back exactly.
    for a_z, a_x in [(0.4, -1.2), (-2.5, 0.3), (0.0, 0.0), (3.0, 3.0)]:
        R = rot.matrix_from_euler_zyx(np.array([a_z, a_y, a_x]))
        e = rot.euler_zyx_from_matrix(R)
        assert np.all(np.isfinite(e))
        np.testing.assert_allclose(rot.matrix_from_euler_zyx(e), R, atol=1e-6)
        assert abs(e[1]) <= math.pi / 2


def test_quaternion_round_trips(rng):
    e = _random_euler(rng, 2000)
    q = rot.quat_wxyz_from_euler_zyx(e)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)
    assert np.all(q[:, 0] >= 0)
    R = rot.matrix_from_euler_zyx(e)
    np.testing.assert_allclose(rot.matrix_from_quat_wxyz(q), R, atol=1e-13)
    np.testing.assert_allclose(rot.matrix_from_quat_wxyz(-q), R, atol=1e-13)  # q and -q: same rotation
    np.testing.assert_allclose(rot.quat_wxyz_from_matrix(R), q, atol=1e-12)
    np.testing.assert_allclose(rot.matrix_from_euler_zyx(rot.euler_zyx_from_quat_wxyz(q)), R, atol=1e-12)


def test_quaternion_of_a_half_turn_is_stable():
    for axis in np.eye(3):
        R = rot.matrix_from_rotvec(math.pi * axis)
        q = rot.quat_wxyz_from_matrix(R)
        np.testing.assert_allclose(abs(q[0]), 0.0, atol=1e-15)
        np.testing.assert_allclose(np.abs(q[1:]), axis, atol=1e-15)


def test_log_exp_round_trip(rng):
    axes = rng.normal(size=(3000, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = rng.uniform(0, math.pi - 1e-6, 3000)
    v = axes * angles[:, None]
    R = rot.matrix_from_rotvec(v)
    np.testing.assert_allclose(rot.rotvec_from_matrix(R), v, atol=1e-9)
    np.testing.assert_allclose(rot.angle_from_matrix(R), angles, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-4, math.pi - 1e-4, math.pi - 1e-7, math.pi])
def test_log_exp_at_the_ends(angle):
    axis = np.array([0.36, -0.48, 0.8])
    v = axis * angle
    R = rot.matrix_from_rotvec(v)
    w = rot.rotvec_from_matrix(R)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(np.linalg.norm(w), angle, atol=1e-9)
    np.testing.assert_allclose(rot.matrix_from_rotvec(w), R, atol=1e-9)  # at pi the sign of the axis is free
    if angle < math.pi - 1e-3:
        np.testing.assert_allclose(w, v, atol=1e-12 + 1e-9 * angle)


def test_rotvec_of_a_known_rotation():
    R = _rz(0.25)
    np.testing.assert_allclose(rot.rotvec_from_matrix(R), [0, 0, 0.25], atol=1e-15)
    np.testing.assert_allclose(rot.angle_from_matrix(_rx(-2.0)), 2.0, atol=1e-14)
