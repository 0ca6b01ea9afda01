"""Accuracy metrics of the paper, and the full errors its magnitude differences hide.

For a measured pose X_e = (t_e, R_e) (string encoders + FK) and a ground-truth pose X_r = (t_r, R_r)
(the robot), both helmet in ring:

paper (eqs. for Delta t and Delta theta):
    dt     = ||t_e|| - ||t_r||                               (mm, signed)
    dtheta = ||(ln R_e)^vee|| - ||(ln R_r)^vee||             (rad, signed)
  a difference of magnitudes: it ignores direction, so a pose displaced the right distance in the wrong
  direction scores 0 (the paper's intent: insensitive to the registration of the two frames).
full errors (reported beside them):
    et     = ||t_e - t_r||                                  (mm, >= 0)
    etheta = angle(R_e^T R_r) = ||(ln R_e^T R_r)^vee||       (rad, >= 0)
combined error (paper eq. 1), from RMS values as in the paper's Tables 3 and 4:
    eps = RMS(dt) + lever * tan(RMS(dtheta)),  lever = 100 mm (the largest head radius)
  check against Table 3's overall row: 0.59 + 100 tan(0.11 deg) = 0.78.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..kinematics.rotations import angle_from_matrix, matrix_from_euler_zyx

HEAD_RADIUS_MM = 100.0


def translation_error_mm(t_e_mm: np.ndarray, t_r_mm: np.ndarray) -> np.ndarray:
    """(..., 3), (..., 3) -> (...,) the paper's dt = ||t_e|| - ||t_r|| (mm)."""
    return np.linalg.norm(t_e_mm, axis=-1) - np.linalg.norm(t_r_mm, axis=-1)


def rotation_error_rad(R_e: np.ndarray, R_r: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3, 3) -> (...,) the paper's dtheta = ||log R_e|| - ||log R_r|| (rad)."""
    return angle_from_matrix(R_e) - angle_from_matrix(R_r)


def full_translation_error_mm(t_e_mm: np.ndarray, t_r_mm: np.ndarray) -> np.ndarray:
    """(..., 3), (..., 3) -> (...,) ||t_e - t_r|| (mm)."""
    return np.linalg.norm(np.asarray(t_e_mm) - np.asarray(t_r_mm), axis=-1)


def full_rotation_error_rad(R_e: np.ndarray, R_r: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3, 3) -> (...,) angle(R_e^T R_r) (rad, in [0, pi])."""
    return angle_from_matrix(np.einsum("...ba,...bc->...ac", R_e, R_r))


def combined_error_mm(dt_mm: float, dtheta_rad: float, lever_mm: float = HEAD_RADIUS_MM) -> float:
    """The paper's eps = dt + lever * tan(dtheta) (mm), applied to RMS values."""
    return float(dt_mm + lever_mm * math.tan(dtheta_rad))


def rms(x: np.ndarray) -> float:
    """Root mean square of a 1-D array (nan for an empty one)."""
    a = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


@dataclass(frozen=True)
class PoseErrors:
    """Per-pose errors, all (n,): dt_mm, dtheta_rad (paper), et_mm, etheta_rad (full)."""

    dt_mm: np.ndarray
    dtheta_rad: np.ndarray
    et_mm: np.ndarray
    etheta_rad: np.ndarray


def pose_errors(poses_e: np.ndarray, poses_r: np.ndarray) -> PoseErrors:
    """(n, 6) measured and (n, 6) ground-truth poses [t_mm, euler_zyx_rad] -> PoseErrors."""
    xe = np.asarray(poses_e, dtype=float)
    xr = np.asarray(poses_r, dtype=float)
    Re, Rr = matrix_from_euler_zyx(xe[..., 3:6]), matrix_from_euler_zyx(xr[..., 3:6])
    return PoseErrors(
        dt_mm=translation_error_mm(xe[..., 0:3], xr[..., 0:3]),
        dtheta_rad=rotation_error_rad(Re, Rr),
        et_mm=full_translation_error_mm(xe[..., 0:3], xr[..., 0:3]),
        etheta_rad=full_rotation_error_rad(Re, Rr),
    )


@dataclass(frozen=True)
class AccuracyRow:
    """One table row: RMS over the poses of one shell (or all). Angles in degrees, as the paper prints them.

    n: poses used; n_excluded: poses left out because FK did not converge
    dt_mm, dtheta_deg, epsilon_mm: the paper's columns; et_mm, etheta_deg, epsilon_full_mm: full errors
    """

    label: str
    displacement: float
    n: int
    n_excluded: int
    dt_mm: float
    dtheta_deg: float
    epsilon_mm: float
    et_mm: float
    etheta_deg: float
    epsilon_full_mm: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def accuracy_row(label: str, displacement: float, errors: PoseErrors, mask: np.ndarray, n_excluded: int) -> AccuracyRow:
    dt, dth = rms(errors.dt_mm[mask]), rms(errors.dtheta_rad[mask])
    et, eth = rms(errors.et_mm[mask]), rms(errors.etheta_rad[mask])
    return AccuracyRow(
        label=label,
        displacement=displacement,
        n=int(mask.sum()),
        n_excluded=n_excluded,
        dt_mm=dt,
        dtheta_deg=math.degrees(dth),
        epsilon_mm=combined_error_mm(dt, dth),
        et_mm=et,
        etheta_deg=math.degrees(eth),
        epsilon_full_mm=combined_error_mm(et, eth),
    )


@dataclass(frozen=True)
class AccuracyTable:
    """Rows per displacement shell and the overall RMS row (over every used pose)."""

    rows: tuple[AccuracyRow, ...]
    overall: AccuracyRow

    def to_dict(self) -> dict:
        return {"rows": [r.to_dict() for r in self.rows], "overall": self.overall.to_dict()}


def accuracy_table(
    poses_e: np.ndarray, poses_r: np.ndarray, displacement: np.ndarray, valid: np.ndarray | None = None
) -> AccuracyTable:
    """Errors of (n, 6) measured against (n, 6) ground-truth poses, grouped by (n,) displacement.

    valid (n,) bool: poses to use (False where FK did not converge: those are counted, never scored).
    """
    err = pose_errors(poses_e, poses_r)
    d = np.asarray(displacement, dtype=float)
    ok = np.ones(d.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    rows = []
    for r in np.unique(d):
        sel = d == r
        rows.append(accuracy_row(f"{r:g}", float(r), err, sel & ok, int((sel & ~ok).sum())))
    overall = accuracy_row("Overall RMS", math.nan, err, ok, int((~ok).sum()))
    return AccuracyTable(rows=tuple(rows), overall=overall)


def poses_relative_to(poses: np.ndarray, reference_pose: np.ndarray) -> np.ndarray:
    """Tare: (n, 6) poses and a (6,) reference pose -> (n, 6) poses T_ref^-1 T (in the reference's frame).

    The reported pose becomes "relative to the reading at the reference", as when a system is zeroed at
    the nominal position.
    """
    from ..kinematics.pose import invert_transform, pose_from_transform, transform_from_pose

    T_ref_inv = invert_transform(transform_from_pose(np.asarray(reference_pose, dtype=float)))
    return pose_from_transform(T_ref_inv @ transform_from_pose(np.asarray(poses, dtype=float)))
