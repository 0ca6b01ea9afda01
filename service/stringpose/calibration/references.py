"""The robot's systematic errors from references outside the calibration data: what a lab measures to fix them.

A calibration against the robot's reports cannot find the robot's registration E (6), its TCP offset d (3) or, with
a length scale per leg, its translation scale k_t: they are gauge freedoms of the calibration data
(robot_errors.py). Four procedures of a lab, each with a physical reference, fix them; each is optional and fixes
only what it can see:

* **pivot** (the robot's TCP calibration): the helmet's centre sits in a fixed cup (a ball in a cone) while the robot
  turns the helmet through several orientations; the true centre does not move, so t(X_j) = q, q unknown. Fixes d.
* **seat** (a registration to a reference on the ring): the helmet's adaptor seated in a kinematic mount fixed to the
  ring, whose pose in the ring frame is known from the ring's inspection, several seatings. Fixes E.
* **length standard**: the helmet's centre moved between the two faces of a gauge block (a certified length) along
  several axes, no rotation; ||t(X_b) - t(X_a)|| = the certified length. Fixes k_t.
* **angle standard**: the helmet turned between the two stops of an angle gauge (a certified angle) about its
  centre; angle(R_a^T R_b) = the certified angle. Fixes k_r (which the calibration data determine only weakly) and,
  turned about each of the ring's axes, the rotation scale's deviations by axis (a_rx, a_ry).

``fit_robot_errors`` solves all that are given at once for the 13 robot parameters of robot_errors.py (E: 3 mm + 3 deg
ZYX, d: 3 mm, k_t, k_r and the rotation scale's deviations by axis a_rx, a_ry) and the pivot point q: Gauss-Newton on
residuals divided by their expected spread (the robot's stated noise and each reference's tolerance), X_j =
true_poses_from_reports(Y_j, p). A direction the given references do not determine (its standard error above
``SE_LIMITS``) is held at 0 and listed in ``not_determined``: it stays a gauge freedom of the calibration, as without
references. ``corrected_poses`` turns the calibration's robot reports into the poses they stand for, against which any
calibration model is fitted: its geometry is then in the ring's frame about the helmet's centre, not in the robot's
registered frame.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from ..kinematics.rotations import angle_from_matrix, matrix_from_euler_zyx, rotvec_from_matrix
from .robot_errors import ROBOT_PARAMETERS, true_poses_from_reports

N_ROBOT = len(ROBOT_PARAMETERS)
PROCEDURES = ("pivot", "seat", "length_standard", "angle_standard")
# the finite-difference step of each unknown (robot parameters in their own units, then q in mm)
_STEPS = (1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5, 1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4)
MAX_ITERATIONS = 30
REL_TOL = 1e-12  # a singular value below this fraction of the largest: no information at all in that direction


def _rows(a, width: int, what: str, pairs: bool = False) -> np.ndarray:
    x = np.asarray(a, dtype=float)
    shape = (x.shape[0], 2, width) if pairs else (x.shape[0], width)
    if x.ndim != len(shape) or x.shape != shape or x.shape[0] == 0 or not np.isfinite(x).all():
        raise ValueError(f"{what} must be finite rows of shape (n, {'2, ' if pairs else ''}{width}), n >= 1; got "
                         f"{x.shape}")  # fmt: skip
    return x


@dataclass(frozen=True)
class ReferenceMeasurements:
    """The robot's reports (pose rows [t_mm, euler_zyx_rad], as in a calibration dataset) during the procedures of
    the module docstring, with what each reference certifies; any procedure may be absent (None)."""

    robot_noise_mm: float  # the robot's stated per-pose noise (RMS magnitude), weighting the residuals
    robot_noise_deg: float
    pivot_reports: np.ndarray | None = None  # (n, 6)
    pivot_tolerance_mm: float = 0.005  # how still the cup holds the centre
    seat_reports: np.ndarray | None = None  # (n, 6)
    seat_pose: np.ndarray | None = None  # (6,) the mount's pose in the ring frame, from the ring's inspection
    seat_tolerance_mm: float = 0.01  # the inspection's uncertainty of that pose
    seat_tolerance_deg: float = 0.005
    length_reports: np.ndarray | None = None  # (m, 2, 6): the two ends of each move across the gauge
    length_mm: np.ndarray | None = None  # (m,) the certified lengths
    length_tolerance_mm: float = 0.001
    angle_reports: np.ndarray | None = None  # (m, 2, 6)
    angle_deg: np.ndarray | None = None  # (m,) the certified angles
    angle_tolerance_deg: float = 0.002
    notes: dict = field(default_factory=dict)  # free text per procedure (how it was measured)

    def __post_init__(self) -> None:
        if not (self.robot_noise_mm > 0 and self.robot_noise_deg > 0):
            raise ValueError("robot_noise_mm and robot_noise_deg must be > 0 (they weight the residuals)")
        if self.pivot_reports is not None:
            object.__setattr__(self, "pivot_reports", _rows(self.pivot_reports, 6, "pivot_reports"))
        if (self.seat_reports is None) != (self.seat_pose is None):
            raise ValueError("seat_reports and seat_pose go together")
        if self.seat_reports is not None:
            object.__setattr__(self, "seat_reports", _rows(self.seat_reports, 6, "seat_reports"))
            object.__setattr__(self, "seat_pose", _rows(np.reshape(self.seat_pose, (1, 6)), 6, "seat_pose")[0])
        for reports, values, what in (
            ("length_reports", "length_mm", "length"),
            ("angle_reports", "angle_deg", "angle"),
        ):
            r, v = getattr(self, reports), getattr(self, values)
            if (r is None) != (v is None):
                raise ValueError(f"{reports} and {values} go together")
            if r is not None:
                r = _rows(r, 6, reports, pairs=True)
                v = np.asarray(v, dtype=float).ravel()
                if v.shape != (r.shape[0],) or not np.isfinite(v).all() or (v <= 0).any():
                    raise ValueError(f"{values} needs one certified {what} > 0 per pair of {reports}")
                object.__setattr__(self, reports, r)
                object.__setattr__(self, values, v)

    @functools.cached_property
    def _stacked(self) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """Every report in one (N, 6) array (pivot, seat, length pairs, angle pairs) and the four counts: the
        robot's chain is inverted once per evaluation of the residuals."""
        parts = [
            np.zeros((0, 6)) if x is None else x.reshape(-1, 6)
            for x in (self.pivot_reports, self.seat_reports, self.length_reports, self.angle_reports)
        ]
        return np.concatenate(parts), tuple(len(x) for x in parts)  # type: ignore[return-value]

    @property
    def procedures(self) -> tuple[str, ...]:
        """The procedures present."""
        have = (self.pivot_reports, self.seat_reports, self.length_reports, self.angle_reports)
        return tuple(p for p, x in zip(PROCEDURES, have, strict=True) if x is not None)


def _rotvec_diff(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(..., 3, 3) pairs -> (..., 3) the rotation vector of Ra^T Rb (rad)."""
    return rotvec_from_matrix(np.einsum("...ba,...bc->...ac", Ra, Rb))


def _with_shared_error(r: np.ndarray, spread: float, shared: float) -> np.ndarray:
    """(n, k) raw residuals of n measurements against one reference whose own error (per component, ``shared``) is
    common to all n, each with its own independent error ``spread`` -> the whitened residuals (n k + k values).

    The reference's error does not average out over the n: with the covariance spread^2 I + shared^2 1 1^T per
    component, r^T C^-1 r = sum_j (r_j - r_mean)^2 / spread^2 + r_mean^2 / (spread^2 / n + shared^2), so the scatter
    about the mean tells the spread and the mean is weighted by what is left of its uncertainty, the reference's."""
    mean = r.mean(axis=0)
    return np.concatenate([((r - mean) / spread).ravel(), mean / math.sqrt(spread**2 / r.shape[0] + shared**2)])


def _redundant(ref: ReferenceMeasurements) -> int:
    """How many more values ``residuals`` returns than there are measured components: _with_shared_error's means
    (3 + 3 for the seat, 1 for each gauge) beside the n scatters, whose sum is 0 per component."""
    _, (_, n_s, n_l, n_a) = ref._stacked
    return 6 * (n_s > 0) + (n_l > 0) + (n_a > 0)


def residuals(u: np.ndarray, ref: ReferenceMeasurements) -> np.ndarray:
    """u: the 13 robot parameters then q (3, mm) -> every residual divided by its expected spread (dimensionless)."""
    reports, (n_p, n_s, n_l, n_a) = ref._stacked
    X_all = true_poses_from_reports(reports, u[:N_ROBOT])
    s_t = ref.robot_noise_mm / math.sqrt(3.0)  # per axis
    s_r = math.radians(ref.robot_noise_deg) / math.sqrt(3.0)
    out = []
    X, X_all = X_all[:n_p], X_all[n_p:]
    if n_p:
        out.append(((X[:, 0:3] - u[N_ROBOT:]) / math.hypot(s_t, ref.pivot_tolerance_mm)).ravel())
    X, X_all = X_all[:n_s], X_all[n_s:]
    if n_s:  # the mount's pose off its certificate is one error for every seating (the tolerance: RMS magnitude)
        assert ref.seat_pose is not None
        out.append(_with_shared_error(X[:, 0:3] - ref.seat_pose[0:3], s_t, ref.seat_tolerance_mm / math.sqrt(3.0)))
        Rs = matrix_from_euler_zyx(ref.seat_pose[3:6])
        dr = _rotvec_diff(np.broadcast_to(Rs, (n_s, 3, 3)), matrix_from_euler_zyx(X[:, 3:6]))
        out.append(_with_shared_error(dr, s_r, math.radians(ref.seat_tolerance_deg) / math.sqrt(3.0)))
    X, X_all = X_all[:n_l].reshape(-1, 2, 6), X_all[n_l:]
    if n_l:  # one gauge block for every move: its true length's error is shared (a single gauge, as on the twin)
        d = np.linalg.norm(X[:, 1, 0:3] - X[:, 0, 0:3], axis=1) - ref.length_mm
        out.append(_with_shared_error(d[:, None], math.sqrt(2.0) * s_t, ref.length_tolerance_mm))
    if n_a:
        R = matrix_from_euler_zyx(X_all.reshape(-1, 2, 6)[..., 3:6])
        a = angle_from_matrix(np.einsum("jba,jbc->jac", R[:, 0], R[:, 1])) - np.radians(ref.angle_deg)
        out.append(_with_shared_error(a[:, None], math.sqrt(2.0) * s_r, math.radians(ref.angle_tolerance_deg)))
    return np.concatenate(out) if out else np.zeros(0)


def _jacobian(u: np.ndarray, ref: ReferenceMeasurements) -> np.ndarray:
    cols = []
    for k, h in enumerate(_STEPS):
        a, b = u.copy(), u.copy()
        a[k] += h
        b[k] -= h
        cols.append((residuals(a, ref) - residuals(b, ref)) / (2 * h))
    return np.stack(cols, axis=1)


@dataclass(frozen=True)
class RobotErrorFit:
    """The robot's systematic errors as the references give them (module docstring)."""

    robot: np.ndarray  # (13,) ROBOT_PARAMETERS' order and units; 0 where not determined
    std_errors: dict[str, float | None]  # None where not determined
    not_determined: list[str]  # robot parameters the given references leave free (gauge freedoms still)
    pivot_point_mm: np.ndarray | None
    procedures: tuple[str, ...]
    chi2_per_dof: float
    n_residuals: int
    iterations: int

    def value(self, name: str) -> float:
        return float(self.robot[ROBOT_PARAMETERS.index(name)])

    def to_dict(self) -> dict:
        return {
            "procedures": list(self.procedures),
            "parameters": list(ROBOT_PARAMETERS),
            "values": {n: float(v) for n, v in zip(ROBOT_PARAMETERS, self.robot, strict=True)},
            "std_errors": dict(self.std_errors),
            "not_determined": list(self.not_determined),
            "pivot_point_mm": None if self.pivot_point_mm is None else self.pivot_point_mm.tolist(),
            "chi2_per_dof": self.chi2_per_dof,
            "n_residuals": self.n_residuals,
            "iterations": self.iterations,
        }


# a parameter whose standard error from the given references exceeds this is taken as not determined by them (held
# at 0, listed in not_determined): mm for E's and d's translations, deg for E's angles, a fraction for k_t and k_r
SE_LIMITS = (0.25, 0.25, 0.25, 0.1, 0.1, 0.1, 0.25, 0.25, 0.25, 0.01, 0.01, 0.01, 0.01)


def _covariance(f: np.ndarray, J: np.ndarray, redundant: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """Residuals and the Jacobian of the active unknowns -> (covariance, null fraction per unknown, chi^2 per
    degree of freedom, ``redundant`` of the residuals not counted: _with_shared_error's); the spreads the residuals
    were divided by are trusted unless the fit says they were optimistic (chi^2 > 1). An unknown with a part in a
    direction nothing determines has no standard error (inf)."""
    scale = np.linalg.norm(J, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    _, sv, vt = np.linalg.svd(J / scale, full_matrices=False)
    keep = sv > REL_TOL * max(sv[0], 1e-300)
    chi2 = float(f @ f) / max(f.size - redundant - int(keep.sum()), 1)
    cov = max(chi2, 1.0) * ((vt[keep].T / sv[keep] ** 2) @ vt[keep]) / np.outer(scale, scale)
    null = np.linalg.norm(vt[~keep], axis=0) if not keep.all() else np.zeros(J.shape[1])
    cov[null > 1e-6, null > 1e-6] = np.inf
    return cov, null, chi2


def _gauss_newton(ref: ReferenceMeasurements, active: np.ndarray, u0: np.ndarray) -> tuple[np.ndarray, int]:
    """Gauss-Newton over the active unknowns from u0 (the others held at 0) -> (u (16,), iterations). Each step is
    a truncated least squares (column-scaled, singular values below 1e-9 of the largest dropped: a direction the
    references do not see is not followed on the finite differences' noise), halved until it lowers the cost (a
    weakly seen direction is far from linear); it ends when no step lowers the cost by more than 1e-12."""
    u = np.where(active, u0, 0.0)
    f = residuals(u, ref)
    cost = float(f @ f)
    it = 0
    while it < MAX_ITERATIONS:
        it += 1
        J = _jacobian(u, ref)[:, active]
        scale = np.linalg.norm(J, axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        step, *_ = np.linalg.lstsq(J / scale, -f, rcond=1e-9)
        step /= scale
        for _ in range(12):
            trial = u.copy()
            trial[active] += step
            f_trial = residuals(trial, ref)
            if float(f_trial @ f_trial) < cost:
                break
            step = step / 2.0
        else:
            break  # no fraction of the step lowers the cost: at the minimum
        new_cost = float(f_trial @ f_trial)
        done = cost - new_cost <= 1e-12 * (1.0 + cost)
        u, f, cost = trial, f_trial, new_cost
        if done:
            break
    return u, it


def _weakest(active: np.ndarray, se: np.ndarray, null: np.ndarray) -> int | None:
    """The robot parameter to hold at 0 next: the one most in a direction nothing determines, else the one whose
    standard error is the largest multiple of its limit; None when every active one is determined."""
    robot = [k for k in range(N_ROBOT) if active[k]]
    if robot and max(null[k] for k in robot) > 1e-6:
        return max(robot, key=lambda k: null[k])
    over = [k for k in robot if not se[k] <= SE_LIMITS[k]]
    return max(over, key=lambda k: se[k] / SE_LIMITS[k]) if over else None


def _std_errors(J_all: np.ndarray, active: np.ndarray, f: np.ndarray | None, redundant: int = 0):
    """The Jacobian of all 16 unknowns -> (SE (16,), null fraction (16,), chi^2 per dof) of the active ones; f None:
    the spreads trusted (chi^2 taken as 1: what the references can determine, before any fit)."""
    J = J_all[:, active]
    cov, null_active, chi2 = _covariance(np.zeros(J.shape[0]) if f is None else f, J, redundant)
    se, null = np.full(N_ROBOT + 3, np.inf), np.zeros(N_ROBOT + 3)
    se[active] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    null[active] = null_active
    return se, null, (1.0 if f is None else chi2)


def fit_robot_errors(ref: ReferenceMeasurements) -> RobotErrorFit:
    """The 13 robot parameters and the pivot point from the references (module docstring). First what they
    determine, at the robot's errors 0: a parameter in a null direction, or whose standard error would exceed
    SE_LIMITS, is held at 0 (one at a time, the weakest first); then Gauss-Newton over the rest."""
    if not ref.procedures:
        raise ValueError("no reference measurement given: the robot's registration, TCP and scales stay gauge freedoms")
    active = np.ones(N_ROBOT + 3, dtype=bool)
    active[N_ROBOT:] = ref.pivot_reports is not None
    u0 = np.zeros(N_ROBOT + 3)
    if ref.pivot_reports is not None:
        u0[N_ROBOT:] = ref.pivot_reports[:, 0:3].mean(axis=0)
    J0 = _jacobian(u0, ref)
    while (k := _weakest(active, *_std_errors(J0, active, None)[:2])) is not None:
        active[k] = False
    u, it = _gauss_newton(ref, active, u0)
    f = residuals(u, ref)
    redundant = _redundant(ref)
    se, _, chi2 = _std_errors(_jacobian(u, ref), active, f, redundant)
    return RobotErrorFit(
        robot=np.where(active[:N_ROBOT], u[:N_ROBOT], 0.0),
        std_errors={n: (float(se[k]) if active[k] else None) for k, n in enumerate(ROBOT_PARAMETERS)},
        not_determined=[n for k, n in enumerate(ROBOT_PARAMETERS) if not active[k]],
        pivot_point_mm=u[N_ROBOT:].copy() if ref.pivot_reports is not None else None,
        procedures=ref.procedures,
        chi2_per_dof=chi2,
        n_residuals=int(f.size) - redundant,
        iterations=it,
    )


def corrected_poses(reports: np.ndarray, fit: RobotErrorFit) -> np.ndarray:
    """(n, 6) the calibration's robot reports -> (n, 6) the poses they stand for once the fitted robot errors are
    taken out (robot_errors.true_poses_from_reports); the parameters not determined stay 0."""
    return true_poses_from_reports(np.asarray(reports, dtype=float), fit.robot)


REFERENCED_SUFFIX = "+refs"  # a model fitted to the poses the references corrected: paper+refs, paper+scale+refs, ...
REFERENCED_MODELS = ("paper", "paper+scale", "paper+guide", "paper+scale+guide")


def referenced_geometries(
    lengths_raw_mm: np.ndarray, reports: np.ndarray, initial, fit: RobotErrorFit, models=REFERENCED_MODELS
) -> dict:
    """Each of ``models`` fitted to the calibration's lengths against the corrected poses (``corrected_poses``) ->
    {model + REFERENCED_SUFFIX: Geometry}: geometries in the ring's frame about the helmet's centre."""
    from .guide_model import GUIDE_MODELS, fit_guide_model
    from .models import fit_model

    X = corrected_poses(reports, fit)
    out = {}
    for m in models:
        name = m + REFERENCED_SUFFIX
        g = fit_guide_model(m, lengths_raw_mm, X, initial).geometry if m in GUIDE_MODELS else None
        g = g if g is not None else fit_model(m, lengths_raw_mm, X, initial).geometry
        out[name] = g.with_name(f"calibration-{name}")
    return out


__all__ = [
    "PROCEDURES",
    "REFERENCED_MODELS",
    "REFERENCED_SUFFIX",
    "referenced_geometries",
    "ReferenceMeasurements",
    "RobotErrorFit",
    "corrected_poses",
    "fit_robot_errors",
    "residuals",
]
