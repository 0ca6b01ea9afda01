"""The tick kernel inlines two rotation formulas (numba: no calls into numpy's batch code on the hot path); each is
pinned here to its reference in kinematics/rotations.py and kinematics/pose.py, so the two can never drift apart:
``core.kernel._quat`` (ZYX Euler -> quaternion, w >= 0) and ``core.kernel._tare`` (the displacement since a tare,
its matrix -> ZYX Euler extraction, including the gimbal lock at a_y = +-90 deg)."""

from __future__ import annotations

import numpy as np

from stringpose.core import kernel
from stringpose.kinematics.pose import invert_transform, pose_from_transform, transform_from_pose
from stringpose.kinematics.rotations import matrix_from_euler_zyx, quat_wxyz_from_euler_zyx

RNG_SEED = 20261222


def _poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(RNG_SEED)
    x = np.empty((n, 6))
    x[:, :3] = rng.uniform(-50.0, 50.0, (n, 3))
    x[:, 3:] = rng.uniform(-np.pi, np.pi, (n, 3))
    x[:, 4] /= 2.0  # a_y in (-pi/2, pi/2)
    return x


def test_the_kernels_quaternion_is_the_reference_one():
    poses = _poses(500)
    q = np.empty(4)
    for p in poses:
        kernel._quat(p, q)
        np.testing.assert_allclose(q, quat_wxyz_from_euler_zyx(p[3:]), atol=1e-12)
        assert q[0] >= 0.0


def test_the_kernels_tare_is_the_reference_displacement():
    poses = _poses(400)
    out = np.empty(6)
    for x, tare in zip(poses[:200], poses[200:], strict=True):
        R, t = matrix_from_euler_zyx(tare[3:]), tare[:3].copy()
        kernel._tare(x, R, t, out)
        ref = pose_from_transform(transform_from_pose(x) @ invert_transform(transform_from_pose(tare)))
        np.testing.assert_allclose(out[:3], ref[:3], atol=1e-9)
        # compare the rotations, not the angles (an angle near +-pi may come out on either side)
        np.testing.assert_allclose(matrix_from_euler_zyx(out[3:]), matrix_from_euler_zyx(ref[3:]), atol=1e-9)
        if np.all(np.abs(ref[3:]) < 3.0):  # away from +-pi the angles themselves agree
            np.testing.assert_allclose(out[3:], ref[3:], atol=1e-9)


def test_the_kernels_tare_at_the_gimbal_lock_extracts_as_the_reference():
    out = np.empty(6)
    for a_y in (np.pi / 2, -np.pi / 2):
        x = np.array([1.0, 2.0, 3.0, 0.4, a_y, 0.0])
        kernel._tare(x, np.eye(3), np.zeros(3), out)
        ref = pose_from_transform(transform_from_pose(x))
        np.testing.assert_allclose(matrix_from_euler_zyx(out[3:]), matrix_from_euler_zyx(ref[3:]), atol=1e-9)
        assert out[5] == 0.0 and ref[5] == 0.0  # both put the whole rotation about z in a_z
