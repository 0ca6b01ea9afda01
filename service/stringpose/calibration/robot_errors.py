"""The robot's systematic errors against the rig's: what the calibration data alone can tell apart.

A calibration fits the rig (attachment points B_i, H_i, offsets dL_i, and with ``paper+scale`` a length scale
k_i per leg) to the robot's reports Y_j. The robot's own systematic errors (rig/errors.py) sit between the true
pose X_j and Y_j: Y = E S(C^-1 X C), E the registration error, C = Trans(d) the TCP offset, S the robot's scale
errors (translation x (1 + k_t), rotation vector's component about ring axis m x (1 + k_r + a_m), a_x = ``a_rx``,
a_y = ``a_ry``, a_z = -(a_rx + a_ry): the scale's deviations by axis from its mean k_r); so X = C S^-1(E^-1 Y) C^-1
and the lengths are

    k_i L_ij + dL_i = || R(X_j) H_i + t(X_j) - B_i ||.

``identifiability`` takes the Jacobian of these residuals over all parameters at once (6 x 8 rig parameters (or
6 x 7 with k_i = 1, the ``paper`` model) and the 13 robot ones: E (3 mm, 3 deg ZYX), d (3 mm), k_t, k_r, a_rx,
a_ry) at a
fitted calibration with the robot's errors at zero, and splits its column-scaled singular vectors into the
determined ones and the null space (singular values below ``rel_tol`` of the largest). A null direction is a
**gauge freedom**: a change of robot parameters that a change of rig parameters undoes exactly, whatever the
poses. For every robot parameter it reports how much of it lies in the null space (1: wholly a gauge freedom, 0:
determined by the data) and, when determined, its standard error (sigma from the fit's residual).

What the algebra says, and the function confirms numerically: with free B_i and H_i, E (6) is the rigid motion of
all B_i and d (3) the common shift of B_i and H_i; with a free k_i per leg, k_t is a common scale of the whole rig
(B_i, H_i, dL_i, k_i and E's and d's translations together): 10 gauge directions. Without k_i (the ``paper`` model,
the encoders' 60 counts/mm trusted) k_t is determined, and is then biased by any common encoder scale error. k_r
is never a gauge freedom: no rig parameter turns a rotation's angle; how well the data determine it depends on
the plan's rotations (the paper plan's +-3 deg: weakly, see docs/accuracy.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..kinematics.geometry import N_LEGS, Geometry

ROBOT_PARAMETERS = (
    *("Ex_mm", "Ey_mm", "Ez_mm", "Eaz_deg", "Eay_deg", "Eax_deg", "dx_mm", "dy_mm", "dz_mm", "k_t", "k_r"),
    *("a_rx", "a_ry"),
)
# the finite-difference step of each robot parameter in its own unit (deg for the angles)
_ROBOT_STEPS = (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-6, 1e-6)


def rotation_scales(robot: np.ndarray) -> np.ndarray:
    """The robot parameters -> (3,) the rotation vector's scale about the ring's x, y, z: 1 + k_r + a_m."""
    p = np.asarray(robot, dtype=float)
    ax, ay = float(p[11]), float(p[12])
    return 1.0 + float(p[10]) + np.array([ax, ay, -(ax + ay)])


def robot_parameters_of(errors) -> np.ndarray:
    """A rig/errors.py RigErrorModel -> its robot parameters (ROBOT_PARAMETERS' order and units)."""
    e = errors
    a = e.robot_rotation_axis_scale_error
    return np.array(
        [
            *e.registration_error_mm,
            *e.registration_error_deg,
            *e.tcp_offset_mm,
            e.robot_translation_scale_error,
            e.robot_rotation_scale_error,
            a[0],
            a[1],
        ]
    )


def true_poses_from_reports(reports: np.ndarray, robot: np.ndarray) -> np.ndarray:
    """(n, 6) robot reports and the 13 robot parameters (ROBOT_PARAMETERS' order and units) -> (n, 6) the poses
    X = C S^-1(E^-1 Y) C^-1 they stand for (the inverse of rig/errors.py's chain, noise aside)."""
    from ..kinematics.pose import invert_transform, pose_from_transform, transform_from_pose
    from ..kinematics.rotations import matrix_from_euler_zyx, matrix_from_rotvec, rotvec_from_matrix

    p = np.asarray(robot, dtype=float)
    T = transform_from_pose(np.asarray(reports, dtype=float))
    E = np.eye(4)
    E[:3, :3] = matrix_from_euler_zyx(np.radians(p[3:6]))
    E[:3, 3] = p[0:3]
    T = invert_transform(E) @ T
    T[..., :3, 3] /= 1.0 + p[9]
    T[..., :3, :3] = matrix_from_rotvec(rotvec_from_matrix(T[..., :3, :3]) / rotation_scales(p))
    C = np.eye(4)
    C[:3, 3] = p[6:9]
    Ci = np.eye(4)
    Ci[:3, 3] = -p[6:9]
    return pose_from_transform(C @ T @ Ci)


def _rig_residuals(rig: np.ndarray, lengths: np.ndarray, X: np.ndarray) -> np.ndarray:
    """rig (6, 8) [B, H, dL, k], (n, 6) true poses -> (6 n,) residuals k L + dL - ||X H - B||."""
    from ..kinematics.rotations import matrix_from_euler_zyx

    R = matrix_from_euler_zyx(X[:, 3:6])
    P = np.einsum("jab,ib->ija", R, rig[:, 3:6]) + X[None, :, 0:3] - rig[:, None, 0:3]
    f = rig[:, 7:8] * lengths.T + rig[:, 6:7] - np.linalg.norm(P, axis=-1)
    return f.ravel()


def _residuals(rig: np.ndarray, robot: np.ndarray, lengths: np.ndarray, reports: np.ndarray) -> np.ndarray:
    """rig (6, 8), the 13 robot parameters -> (6 n,) residuals with the poses the reports stand for."""
    return _rig_residuals(rig, lengths, true_poses_from_reports(reports, robot))


def _singular(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Singular values and right singular vectors of a tall A through its R factor (the same values; U, which is
    not needed, never formed)."""
    _, sv, vt = np.linalg.svd(np.linalg.qr(A, mode="r"))
    return sv, vt


@dataclass(frozen=True)
class Identifiability:
    """What the calibration data determine of the robot's systematic errors (module docstring)."""

    with_length_scale: bool
    n_poses: int
    gauge_dimension: int
    singular_values: np.ndarray  # of the column-scaled Jacobian, descending
    null_fraction: dict[str, float]  # robot parameter -> the part of it in the null space (0 .. 1)
    std_errors: dict[str, float | None]  # robot parameter -> SE when determined (null fraction < 1e-3)
    gauge_directions: list[dict[str, float]]  # each null direction's robot components (unit: per parameter)
    sigma_mm: float
    residual_scale_mismatch: float  # ||J v - f|| / ||f|| of the common-scale direction (nan without k_i)
    gauge_parameters: list[str]  # the robot parameters a gauge freedom moves: not determined by the data

    def to_dict(self) -> dict:
        return {
            "with_length_scale": self.with_length_scale,
            "n_poses": self.n_poses,
            "gauge_dimension": self.gauge_dimension,
            "smallest_singular_values": self.singular_values[-14:].tolist(),
            "null_fraction": dict(self.null_fraction),
            "std_errors": dict(self.std_errors),
            "gauge_directions": [dict(g) for g in self.gauge_directions],
            "sigma_mm": self.sigma_mm,
            "gauge_parameters": list(self.gauge_parameters),
            "residual_scale_mismatch": self.residual_scale_mismatch,
            "determined": [n for n in ROBOT_PARAMETERS if n not in self.gauge_parameters],
            "parameters": list(ROBOT_PARAMETERS),
        }


def _joint_jacobian(rig: np.ndarray, robot: np.ndarray, L: np.ndarray, Y: np.ndarray, rig_cols: int):
    """Central differences of the residuals over the rig's columns (at the poses the reports give with the robot's
    errors at zero) and the robot's parameters -> (J, those poses)."""
    cols = []
    X0 = true_poses_from_reports(Y, robot)  # the rig's columns all see these poses
    for i in range(N_LEGS):
        for c in range(rig_cols):
            h = 1e-6 if c == 7 else 1e-3
            a, b = rig.copy(), rig.copy()
            a[i, c] += h
            b[i, c] -= h
            cols.append((_rig_residuals(a, L, X0) - _rig_residuals(b, L, X0)) / (2 * h))
    for c, h in enumerate(_ROBOT_STEPS):
        a, b = robot.copy(), robot.copy()
        a[c] += h
        b[c] -= h
        cols.append((_residuals(rig, a, L, Y) - _residuals(rig, b, L, Y)) / (2 * h))
    return np.stack(cols, axis=1), X0


def _with_common_scale(J, f, rig, rig_cols: int, scale, N):
    """The null directions plus the common scale (B, H, dL, k all x sigma, 1 + k_t / sigma) -> (N, mismatch).

    J v = f, the residual itself: not a null direction, but what it "determines" is only the size of the residuals
    (a smaller rig fits with smaller residuals in mm), no information about k_t; treated as a gauge freedom."""
    n_rig = N_LEGS * rig_cols
    v = np.zeros(J.shape[1])
    v[:n_rig] = rig[:, :rig_cols].ravel()
    v[n_rig + ROBOT_PARAMETERS.index("k_t")] = -1.0
    # J v = f exactly for this model at robot errors 0 (checked, relative to ||f||)
    scale_mismatch = float(np.linalg.norm(J @ v - f) / max(np.linalg.norm(f), 1e-300))
    v = v * scale
    if N.size:
        v = v - N.T @ (N @ v)
    v = v / np.linalg.norm(v)
    return (np.vstack([N, v]) if N.size else v[None, :]), scale_mismatch


def _gauge_directions(N, n_rig: int, scale) -> list[dict[str, float]]:
    """The gauge freedoms' robot part, in the parameters' own units: an orthonormal basis of the span."""
    robot_part = N[:, n_rig:] / scale[n_rig:]
    _, s, w = np.linalg.svd(robot_part, full_matrices=False)
    directions = []
    for row, sval in zip(w, s, strict=False):
        if sval < 1e-9 * max(s[0], 1e-300):
            continue
        row = row / np.abs(row).max()
        directions.append({n: round(float(x), 4) for n, x in zip(ROBOT_PARAMETERS, row, strict=True) if abs(x) > 1e-3})
    return directions


def identifiability(
    lengths_raw_mm: np.ndarray,
    reports: np.ndarray,
    geometry: Geometry,
    with_length_scale: bool = True,
    rel_tol: float = 1e-7,
) -> Identifiability:
    """The joint Jacobian's null space at ``geometry`` (a calibration fitted to these data: paper or paper+scale)
    with the robot's errors at zero -> Identifiability. Central differences: the model is smooth and the step
    sizes (_ROBOT_STEPS; 1e-3 mm, 1e-6 for k) are far inside its curvature."""
    L = np.asarray(lengths_raw_mm, dtype=float)
    Y = np.asarray(reports, dtype=float)
    rig = np.zeros((N_LEGS, 8))
    rig[:, 0:7] = geometry.params
    rig[:, 7] = geometry.length_scale
    robot = np.zeros(len(ROBOT_PARAMETERS))
    rig_cols = 8 if with_length_scale else 7
    n_rig = N_LEGS * rig_cols
    J, X0 = _joint_jacobian(rig, robot, L, Y, rig_cols)
    f = _rig_residuals(rig, L, X0)
    scale = np.linalg.norm(J, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    Js = J / scale
    sv, vt = _singular(Js)
    N = vt[sv < rel_tol * sv[0]]  # (g, p) exact null directions, scaled coordinates
    if with_length_scale:
        N, scale_mismatch = _with_common_scale(J, f, rig, rig_cols, scale, N)
    else:
        scale_mismatch = math.nan
    P = np.eye(J.shape[1]) - N.T @ N
    svc, vtc = _singular(Js @ P)
    keep = svc > rel_tol * svc[0]
    dof = max(J.shape[0] - int(keep.sum()), 1)
    sigma2 = float(f @ f) / dof
    cov = sigma2 * ((vtc[keep].T / svc[keep] ** 2) @ vtc[keep]) / np.outer(scale, scale)
    null_fraction: dict[str, float] = {}
    std_errors: dict[str, float | None] = {}
    for k, name in enumerate(ROBOT_PARAMETERS):
        j = n_rig + k
        frac = float(np.linalg.norm(N[:, j]))
        null_fraction[name] = min(frac, 1.0)
        std_errors[name] = float(math.sqrt(max(cov[j, j], 0.0))) if frac < 1e-6 else None
    directions = _gauge_directions(N, n_rig, scale)
    return Identifiability(
        with_length_scale=with_length_scale,
        n_poses=int(L.shape[0]),
        gauge_dimension=int(N.shape[0]),
        singular_values=sv,
        null_fraction=null_fraction,
        std_errors=std_errors,
        gauge_directions=directions,
        sigma_mm=math.sqrt(sigma2),
        residual_scale_mismatch=scale_mismatch,
        gauge_parameters=[n for n in ROBOT_PARAMETERS if null_fraction[n] >= 1e-6],
    )


@dataclass(frozen=True)
class RotationScaleFit:
    """k_r fitted with the rig: the model's fit to the reports with their rotations divided by (1 + k_r)."""

    k_r: float
    fit: object  # models.ModelFit of ``model`` on the corrected reports
    model: str
    cost_mm2: float  # sum over legs of the residual RMS squared at k_r
    cost_at_zero_mm2: float

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "k_r": self.k_r,
            "cost_mm2": self.cost_mm2,
            "cost_at_zero_mm2": self.cost_at_zero_mm2,
        }


def fit_rotation_scale(
    lengths_raw_mm: np.ndarray,
    reports: np.ndarray,
    initial: Geometry,
    model: str = "paper+scale",
    bound: float = 0.3,
) -> RotationScaleFit:
    """The robot's rotation scale error k_r, the one robot parameter the data determine with free attachment points
    and scales (``identifiability``), fitted with the rig: the model's least squares is minimised over k_r (a
    bounded scalar search, |k_r| <= bound; each step one fit of ``model``). The geometry (``fit.geometry``) is an
    ordinary calibration: the core applies it as any other."""
    from scipy.optimize import minimize_scalar

    from .models import fit_model

    def fitted(k: float):
        p = np.zeros(len(ROBOT_PARAMETERS))
        p[ROBOT_PARAMETERS.index("k_r")] = k
        fit = fit_model(model, lengths_raw_mm, true_poses_from_reports(reports, p), initial)
        return fit, float(np.sum(fit.residual_rms_mm**2))

    res = minimize_scalar(lambda k: fitted(k)[1], bounds=(-bound, bound), method="bounded", options={"xatol": 1e-4})
    fit, cost = fitted(float(res.x))
    return RotationScaleFit(k_r=float(res.x), fit=fit, model=model, cost_mm2=cost, cost_at_zero_mm2=fitted(0.0)[1])


__all__ = [
    "ROBOT_PARAMETERS",
    "Identifiability",
    "RotationScaleFit",
    "fit_rotation_scale",
    "identifiability",
    "robot_parameters_of",
    "rotation_scales",
    "true_poses_from_reports",
]
