"""The frames and directions of the exported transforms (docs/reconstruction.md has the figure).

* ``T_ring_helmet`` -- a pose sample: the helmet in the ring's frame (messages.py).
* ``T_scanner_ring`` -- the registration, a fixed 4x4 (config ``reconstruction.scanner_from_ring``): ring
  coordinates -> scanner (list-mode, gantry) coordinates.
* ``T_scanner_helmet(t) = T_scanner_ring @ T_ring_helmet(t)`` -- the head in scanner coordinates.
* ``M(t) = T_scanner_helmet(t) @ inv(T_scanner_helmet(ref))`` -- the head's motion since the reference (the first
  motion frame), in scanner coordinates: a point fixed to the head at x (scanner coordinates, at the reference)
  is at ``M(t) x`` at time t. Its inverse moves an event detected at t back to where the head was at the
  reference, which is also the scanner's pose relative to a head held still (PETSIRD's gantry movement).
"""

from __future__ import annotations

import numpy as np

from ..kinematics.pose import check_rigid_transform
from ..kinematics.rotations import euler_zyx_from_matrix, matrix_from_quat_wxyz


def ring_helmet(pos_mm: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """(n, 3), (n, 4) -> (n, 4, 4) T_ring_helmet."""
    n = len(pos_mm)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = matrix_from_quat_wxyz(quat_wxyz) if n else np.zeros((0, 3, 3))
    T[:, :3, 3] = pos_mm
    T[:, 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Rigid inverses of (..., 4, 4)."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def check_registration(T: np.ndarray) -> np.ndarray:
    """ValueError unless T is a 4x4 rigid transform (kinematics/pose.py ``check_rigid_transform``)."""
    return check_rigid_transform(T, "the scanner-to-ring registration")


def euler_zyx_deg(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 3) intrinsic ZYX angles [a_z, a_y, a_x] in degrees."""
    return np.degrees(euler_zyx_from_matrix(T[..., :3, :3]))
