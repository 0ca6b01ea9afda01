"""The 6-vector pose used by FK and its conversions.

A pose vector is ``x = [t_x, t_y, t_z, a_z, a_y, a_x]``: the helmet's origin in the ring frame (mm)
followed by intrinsic ZYX Euler angles (rad; roll a_z, pitch a_y, yaw a_x, as in the paper).
It is the helmet-in-base transform T_base_helmet: ``p_base = R @ p_helmet + t``.
"""

from __future__ import annotations

import numpy as np

from .rotations import euler_zyx_from_matrix, matrix_from_euler_zyx

NOMINAL_POSE = np.zeros(6)
NOMINAL_POSE.setflags(write=False)


def transform_from_pose(pose: np.ndarray) -> np.ndarray:
    """(..., 6) pose vectors -> (..., 4, 4) homogeneous transforms T_base_helmet."""
    x = np.asarray(pose, dtype=float)
    T = np.zeros(x.shape[:-1] + (4, 4))
    T[..., :3, :3] = matrix_from_euler_zyx(x[..., 3:6])
    T[..., :3, 3] = x[..., 0:3]
    T[..., 3, 3] = 1.0
    return T


def pose_from_transform(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) homogeneous transforms -> (..., 6) pose vectors."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], euler_zyx_from_matrix(T[..., :3, :3])], axis=-1)


def invert_transform(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms -> their inverses."""
    T = np.asarray(T, dtype=float)
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    Ti[..., 3, 3] = 1.0
    return Ti


def check_rigid_transform(T: np.ndarray, what: str) -> np.ndarray:
    """``T`` as a float (4, 4) array; ValueError naming ``what`` unless it is a rigid transform: finite, its rotation
    orthonormal with det +1 (to 1e-6), its last row 0 0 0 1. The one check of a configured or given registration."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6:
        raise ValueError(f"{what}: its rotation is not orthonormal with det +1")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{what}: the last row must be 0 0 0 1")
    return T
