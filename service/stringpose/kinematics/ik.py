"""Inverse kinematics and the inverse Jacobian (vectorized numpy).

Leg vector ``P_i = R @ H_i + t - B_i`` (ring frame, mm); geometric length ``L_i = ||P_i||``.
The inverse Jacobian ``J = dL/dx`` (6 x 6) for the pose vector ``x = [t, a_z, a_y, a_x]`` has rows
``[u_i, (R H_i x u_i) @ E(a)]`` with ``u_i = P_i / L_i`` and ``E`` the map from ZYX Euler-angle rates to
the angular velocity in the ring frame: ``omega = E @ [a_z', a_y', a_x']``.
"""

from __future__ import annotations

import numpy as np

from .geometry import Geometry
from .rotations import matrix_from_euler_zyx


def leg_vectors_from_pose(pose: np.ndarray, geometry: Geometry) -> np.ndarray:
    """(..., 6) poses -> (..., 6, 3) leg vectors P_i = R H_i + t - B_i (ring frame, mm)."""
    x = np.asarray(pose, dtype=float)
    R = matrix_from_euler_zyx(x[..., 3:6])
    RH = np.einsum("...jk,ik->...ij", R, geometry.helmet_mm)
    return RH + x[..., None, 0:3] - geometry.base_mm


def lengths_from_pose(pose: np.ndarray, geometry: Geometry) -> np.ndarray:
    """(..., 6) poses -> (..., 6) geometric leg lengths ||R H_i + t - B_i|| (mm), plus r_i phi_i where the
    geometry has an exit guide (geometry.py; the same length FK solves for)."""
    P = leg_vectors_from_pose(pose, geometry)
    n = np.linalg.norm(P, axis=-1)
    if not geometry.has_guide:
        return n
    c = np.clip(np.einsum("...ia,ia->...i", P, geometry.guide_axis) / n, -1.0, 1.0)
    return n + geometry.guide_radius_mm * np.arccos(c)


def raw_lengths_from_pose(pose: np.ndarray, geometry: Geometry) -> np.ndarray:
    """(..., 6) poses -> (..., 6) what the encoders read (mm): geometric length minus dL_i (divided by the
    geometry's length scale k_i when it has one)."""
    raw = lengths_from_pose(pose, geometry) - geometry.dl_mm
    return raw / geometry.length_scale if geometry.has_length_scale else raw


def geometric_from_raw_lengths(raw_mm: np.ndarray, geometry: Geometry) -> np.ndarray:
    """(..., 6) encoder readings (mm) -> (..., 6) geometric lengths (mm): raw + dL_i (k_i raw + dL_i with a
    length scale)."""
    return geometry.lengths_from_raw_mm(raw_mm)


def euler_rate_matrix(euler_zyx_rad: np.ndarray) -> np.ndarray:
    """(..., 3) ZYX angles -> (..., 3, 3) E with omega_base = E @ d/dt [a_z, a_y, a_x]."""
    e = np.asarray(euler_zyx_rad, dtype=float)
    cz, sz = np.cos(e[..., 0]), np.sin(e[..., 0])
    cy, sy = np.cos(e[..., 1]), np.sin(e[..., 1])
    E = np.zeros(e.shape[:-1] + (3, 3))
    E[..., 2, 0] = 1.0
    E[..., 0, 1] = -sz
    E[..., 1, 1] = cz
    E[..., 0, 2] = cz * cy
    E[..., 1, 2] = sz * cy
    E[..., 2, 2] = -sy
    return E


def inverse_jacobian(pose: np.ndarray, geometry: Geometry) -> np.ndarray:
    """(..., 6) poses -> (..., 6, 6) inverse Jacobian dL/dx (mm per mm, mm per rad)."""
    x = np.asarray(pose, dtype=float)
    R = matrix_from_euler_zyx(x[..., 3:6])
    RH = np.einsum("...jk,ik->...ij", R, geometry.helmet_mm)
    P = RH + x[..., None, 0:3] - geometry.base_mm
    n = np.linalg.norm(P, axis=-1, keepdims=True)
    U = P / n
    if geometry.has_guide:  # as kinematics/fk.py's jacobian_into: u + d(r phi)/dP
        a = geometry.guide_axis
        G = a - np.einsum("...ia,ia->...i", U, a)[..., None] * U
        gn = np.linalg.norm(G, axis=-1, keepdims=True)
        f = np.where(gn > 1e-12, geometry.guide_radius_mm[:, None] / (n * np.where(gn > 1e-12, gn, 1.0)), 0.0)
        U = U - f * G
    W = np.cross(RH, U)
    E = euler_rate_matrix(x[..., 3:6])
    return np.concatenate([U, np.einsum("...ij,...jk->...ik", W, E)], axis=-1)
