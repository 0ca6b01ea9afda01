"""Rotation conversions, vectorized over leading axes.

Conventions (the paper's):
- Euler angles are intrinsic ZYX: ``R = Rz(a_z) @ Ry(a_y) @ Rx(a_x)``, stored in that order as
  ``euler_zyx_rad = [a_z, a_y, a_x]``; the paper calls a_z roll, a_y pitch and a_x yaw.
- Quaternions are unit, scalar first ``[w, x, y, z]``, with ``w >= 0`` on output.
- Rotation vectors are axis * angle (rad), angle in [0, pi]: the log map's ``(ln R)^vee``.

All functions take arrays with any number of leading axes: ``(..., 3)`` angles or vectors,
``(..., 4)`` quaternions, ``(..., 3, 3)`` matrices -- except :func:`matrix_from_euler_zyx_scalar`, the one pose
form for code that handles a single pose in plain Python (numpy's per-call cost would dominate there) and, compiled,
for the numba kernels (``fk.rotation_zyx``). Inputs are not validated here (the callers validate once at the edge).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "matrix_from_euler_zyx",
    "matrix_from_euler_zyx_scalar",
    "euler_zyx_from_matrix",
    "quat_wxyz_from_matrix",
    "matrix_from_quat_wxyz",
    "rotvec_from_matrix",
    "matrix_from_rotvec",
    "angle_from_matrix",
    "quat_wxyz_from_euler_zyx",
    "euler_zyx_from_quat_wxyz",
]


def matrix_from_euler_zyx(euler_zyx_rad: np.ndarray) -> np.ndarray:
    """(..., 3) intrinsic ZYX angles [a_z, a_y, a_x] (rad) -> (..., 3, 3) rotation matrices."""
    e = np.asarray(euler_zyx_rad, dtype=float)
    cz, sz = np.cos(e[..., 0]), np.sin(e[..., 0])
    cy, sy = np.cos(e[..., 1]), np.sin(e[..., 1])
    cx, sx = np.cos(e[..., 2]), np.sin(e[..., 2])
    R = np.empty(e.shape[:-1] + (3, 3))
    R[..., 0, 0] = cz * cy
    R[..., 0, 1] = cz * sy * sx - sz * cx
    R[..., 0, 2] = cz * sy * cx + sz * sx
    R[..., 1, 0] = sz * cy
    R[..., 1, 1] = sz * sy * sx + cz * cx
    R[..., 1, 2] = sz * sy * cx - cz * sx
    R[..., 2, 0] = -sy
    R[..., 2, 1] = cy * sx
    R[..., 2, 2] = cy * cx
    return R


def matrix_from_euler_zyx_scalar(az: float, ay: float, ax: float) -> tuple[tuple[float, float, float], ...]:
    """One pose's intrinsic ZYX angles (rad) -> its rotation matrix as three rows (plain floats).

    The scalar form of :func:`matrix_from_euler_zyx` (the same products in the same order), for
    callers that hold one pose in plain Python: the core's tare, the emulator's pure-Python IK. Pure arithmetic on
    ``math``, so numba compiles it as it is: the FK and tick kernels call it as ``fk.rotation_zyx``, inlined.
    """
    cz, sz = math.cos(az), math.sin(az)
    cy, sy = math.cos(ay), math.sin(ay)
    cx, sx = math.cos(ax), math.sin(ax)
    return (
        (cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx),
        (sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx),
        (-sy, cy * sx, cy * cx),
    )


def euler_zyx_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) intrinsic ZYX angles [a_z, a_y, a_x] (rad).

    a_y is in [-pi/2, pi/2]; at the gimbal lock (|a_y| = pi/2) a_x is set to 0 and the whole
    rotation about z goes into a_z.
    """
    R = np.asarray(R, dtype=float)
    sy = np.clip(-R[..., 2, 0], -1.0, 1.0)
    a_y = np.arcsin(sy)
    cy = np.hypot(R[..., 0, 0], R[..., 1, 0])
    regular = cy > 1e-9
    a_z = np.where(regular, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(-R[..., 0, 1], R[..., 1, 1]))
    a_x = np.where(regular, np.arctan2(R[..., 2, 1], R[..., 2, 2]), 0.0)
    return np.stack([a_z, a_y, a_x], axis=-1)


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions [w, x, y, z], w >= 0.

    Uses the numerically stable branch per element (largest diagonal term).
    """
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate |components| squared*4; pick the largest for stability.
    cand = np.stack([1.0 + trace, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], axis=-1)[..., 0], 1e-300)) * 2.0
    q = np.empty(R.shape[:-2] + (4,))
    r21_m_r12 = R[..., 2, 1] - R[..., 1, 2]
    r02_m_r20 = R[..., 0, 2] - R[..., 2, 0]
    r10_m_r01 = R[..., 1, 0] - R[..., 0, 1]
    r21_p_r12 = R[..., 2, 1] + R[..., 1, 2]
    r02_p_r20 = R[..., 0, 2] + R[..., 2, 0]
    r10_p_r01 = R[..., 1, 0] + R[..., 0, 1]
    w = np.select([k == 0, k == 1, k == 2, k == 3], [0.25 * s, r21_m_r12 / s, r02_m_r20 / s, r10_m_r01 / s])
    x = np.select([k == 0, k == 1, k == 2, k == 3], [r21_m_r12 / s, 0.25 * s, r10_p_r01 / s, r02_p_r20 / s])
    y = np.select([k == 0, k == 1, k == 2, k == 3], [r02_m_r20 / s, r10_p_r01 / s, 0.25 * s, r21_p_r12 / s])
    z = np.select([k == 0, k == 1, k == 2, k == 3], [r10_m_r01 / s, r02_p_r20 / s, r21_p_r12 / s, 0.25 * s])
    q[..., 0], q[..., 1], q[..., 2], q[..., 3] = w, x, y, z
    q *= np.where(q[..., :1] < 0.0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q


def matrix_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions [w, x, y, z] (normalized here) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """Log map: (..., 3, 3) rotation matrices -> (..., 3) rotation vectors (axis * angle, rad).

    Computed through the quaternion, which is accurate near 0 and near pi alike.
    """
    q = quat_wxyz_from_matrix(R)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    # angle / s -> 2 as s -> 0 (small-angle limit)
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * scale[..., None]


def matrix_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Exp map: (..., 3) rotation vectors (rad) -> (..., 3, 3) rotation matrices (Rodrigues)."""
    v = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 as angle -> 0
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    q = np.concatenate([np.cos(half)[..., None], v * k[..., None]], axis=-1)
    return matrix_from_quat_wxyz(q)


def angle_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (...,) rotation angle ||(ln R)^vee|| in [0, pi] (rad)."""
    return np.linalg.norm(rotvec_from_matrix(R), axis=-1)


def quat_wxyz_from_euler_zyx(euler_zyx_rad: np.ndarray) -> np.ndarray:
    """(..., 3) intrinsic ZYX angles (rad) -> (..., 4) quaternions [w, x, y, z], w >= 0."""
    e = np.asarray(euler_zyx_rad, dtype=float)
    cz, sz = np.cos(0.5 * e[..., 0]), np.sin(0.5 * e[..., 0])
    cy, sy = np.cos(0.5 * e[..., 1]), np.sin(0.5 * e[..., 1])
    cx, sx = np.cos(0.5 * e[..., 2]), np.sin(0.5 * e[..., 2])
    q = np.stack(
        [
            cz * cy * cx + sz * sy * sx,
            cz * cy * sx - sz * sy * cx,
            cz * sy * cx + sz * cy * sx,
            sz * cy * cx - cz * sy * sx,
        ],
        axis=-1,
    )
    return q * np.where(q[..., :1] < 0.0, -1.0, 1.0)


def euler_zyx_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions [w, x, y, z] -> (..., 3) intrinsic ZYX angles (rad)."""
    return euler_zyx_from_matrix(matrix_from_quat_wxyz(q))
