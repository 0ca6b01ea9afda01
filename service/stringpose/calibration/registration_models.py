"""Calibration models that hold the attachment points fixed and fit the robot's registration and TCP offset.

Why fixed attachment points. Next to free per-leg B_i and H_i (the paper's model) a robot-to-ring registration
and a TCP offset are exact gauge freedoms (calibration/models.py): a fitted geometry absorbs them. They become
identifiable, and physically meaningful, when the attachment points are known, from the rig's drawings checked by
measurement or, better, from an earlier calibration of the same rig; then what is left to find is how the robot
sits against the ring (it was remounted, re-registered, a new helmet adaptor moved the TCP), the homing offsets
dL_i and, optionally, the spools' length scales k_i. The gauge is fixed by fixing B_i and H_i at the ``initial``
geometry (a stored calibration); nothing else is held.

The measurement model (the convention of rig/errors.py, whose sources these models fit). The robot reports Y_j
(helmet in ring, through the registration read at the nominal pose); the true helmet pose X_j is

    X_j = D E^-1 Y_j D^-1,   E = (R(e_az, e_ay, e_ax), e_t)   the registration error (the report is E X),
                             D = Trans(d)                     the TCP offset d (helmet frame, mm)

and leg i of the rig reads L_ij with  k_i L_ij + dL_i = ||X_j H_i - B_i||  (k_i = 1 without ``+scale``). The
residual per pose and leg is f_ij = k_i L_ij + dL_i - ||X_j H_i - B_i||; all legs are solved jointly (E and d
are shared), by Gauss-Newton with a central-difference Jacobian (the model is cheap: 6 n residuals, at most 21
parameters), the paper's stopping rule (0.01 % cost change) plus a residual floor and an iteration cap.

Parameters (names and units, in this order; only the terms the model asks for):

    registration: Ex_mm, Ey_mm, Ez_mm, Eaz_deg, Eay_deg, Eax_deg   (the error model's registration_error_mm/_deg)
    tcp:          dx_mm, dy_mm, dz_mm                               (the error model's tcp_offset_mm)
    always:       dL1..dL6 (mm)
    scale:        k1..k6 (dimensionless; k_i = 1 / (1 + s_i) for an encoder scale error s_i)

A TCP offset is seen only through rotations (a rotation R about the helmet centre reads as a translation (R - I)d):
with the plan's +-3 deg it is weakly determined; the optimal plan's 10 deg excite it ten times more strongly.

What the core gets (it applies only attachment points, offsets and per-leg scales). The fit is folded into the
attachment points, so that the core reports the pose in the robot's registered frame, as a calibration of the
paper's model does (its free B_i, H_i absorb the same transforms):

    ||X H_i - B_i|| = ||D E^-1 Y D^-1 H_i - B_i|| = ||Y H_i' - B_i'||,   H_i' = H_i - d,  B_i' = E (B_i - d)

(E acting on a point as R_E p + e_t; the rotation leaves the norm unchanged). The stored geometry is (B', H', dL,
k): a pose the core computes from it is the pose the robot would report (without its noise), which is what every
evaluation compares against. The report keeps E, d, the offsets and scales (the unfolded attachment points
are the initial geometry's).

Uncertainty: the robot's per-pose error is shared by a pose's six residuals, so the covariance is clustered by pose
(the sandwich (J^T J)^-1 (sum_j J_j^T f_j f_j^T J_j) (J^T J)^-1 x n / (n - p), J_j and f_j the six rows of pose
j), not sigma^2 (J^T J)^-1: with the robot's 0.1 mm noise the latter is about 20 % optimistic. The condition
number is that of the column-scaled J; above ``max_condition`` the fit is refused with the weakest direction named.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.rotations import matrix_from_euler_zyx
from .gauss_newton import CalibrationInputError, GaussNewtonOptions, _checked_arrays, _checked_spreads

BASE = "offsets"  # attachment points fixed, dL_i fitted: the smallest model of this family
TERMS = ("registration", "tcp", "scale")  # canonical order of the optional terms in a model name
REGISTRATION_NAMES = ("Ex_mm", "Ey_mm", "Ez_mm", "Eaz_deg", "Eay_deg", "Eax_deg")
TCP_NAMES = ("dx_mm", "dy_mm", "dz_mm")
OFFSET_NAMES = tuple(f"dL{i + 1}_mm" for i in range(N_LEGS))
SCALE_NAMES = tuple(f"k{i + 1}" for i in range(N_LEGS))
# Jacobian steps by parameter kind (central differences; the residual is smooth, these are far above rounding)
_STEP = {"mm": 1e-5, "deg": 1e-5, "k": 1e-7}


def model_terms(model: str) -> tuple[str, ...] | None:
    """The optional terms of a fixed-attachment model name (``offsets``, ``offsets+registration+tcp``, ...), in
    canonical order; None if ``model`` is not such a name (terms unknown, repeated or out of order)."""
    parts = model.split("+")
    if parts[0] != BASE:
        return None
    terms = tuple(parts[1:])
    if len(set(terms)) != len(terms) or any(t not in TERMS for t in terms):
        return None
    if list(terms) != sorted(terms, key=TERMS.index):
        return None
    return terms


def fixed_attachment_models() -> tuple[str, ...]:
    """Every model of this family, smallest first: offsets, offsets+tcp, offsets+registration, ..."""
    out = []
    for mask in range(1 << len(TERMS)):
        terms = [t for j, t in enumerate(TERMS) if mask >> j & 1]
        out.append("+".join([BASE, *terms]))
    return tuple(sorted(out, key=lambda m: (len(parameter_names(m)), m)))


def parameter_names(model: str) -> tuple[str, ...]:
    terms = model_terms(model)
    if terms is None:
        raise CalibrationInputError(f"{model!r} is not a fixed-attachment model")
    names: list[str] = []
    if "registration" in terms:
        names += REGISTRATION_NAMES
    if "tcp" in terms:
        names += TCP_NAMES
    names += OFFSET_NAMES
    if "scale" in terms:
        names += SCALE_NAMES
    return tuple(names)


def _unpack(model_names: tuple[str, ...], theta: np.ndarray):
    v = dict(zip(model_names, theta, strict=True))
    e_t = np.array([v.get(n, 0.0) for n in REGISTRATION_NAMES[0:3]])
    e_deg = np.array([v.get(n, 0.0) for n in REGISTRATION_NAMES[3:6]])
    d = np.array([v.get(n, 0.0) for n in TCP_NAMES])
    dl = np.array([v[n] for n in OFFSET_NAMES])
    k = np.array([v.get(n, 1.0) for n in SCALE_NAMES])
    return e_t, e_deg, d, dl, k


def true_helmet_points_mm(
    base_mm: np.ndarray,
    helmet_mm: np.ndarray,
    e_t: np.ndarray,
    e_deg: np.ndarray,
    d: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
) -> np.ndarray:
    """(6, n, 3) P_ij = X_j H_i - B_i with X_j = D E^-1 Y_j D^-1 (module docstring); R (n, 3, 3), t (n, 3) of Y_j."""
    RE = matrix_from_euler_zyx(np.radians(e_deg))
    # Y_j D^-1 H_i = R_j (H_i - d) + t_j ; E^-1 p = RE^T (p - e_t) ; then + d
    q = np.einsum("jab,ib->ija", R, helmet_mm - d) + t[None, :, :]
    p = np.einsum("ba,ijb->ija", RE, q - e_t) + d
    return p - base_mm[:, None, :]


def _residuals(names, theta, geometry: Geometry, L, R, t) -> np.ndarray:
    e_t, e_deg, d, dl, k = _unpack(names, theta)
    P = true_helmet_points_mm(geometry.base_mm, geometry.helmet_mm, e_t, e_deg, d, R, t)
    return (L * k[None, :]).T + dl[:, None] - np.linalg.norm(P, axis=-1)  # (6, n)


def _jacobian(names, theta, geometry, L, R, t) -> np.ndarray:
    """(6 n, p) d f / d theta by central differences (dL_i and k_i enter linearly: exact for them)."""
    cols = []
    for j, name in enumerate(names):
        h = _STEP["k"] if name.startswith("k") else _STEP["deg" if name.endswith("_deg") else "mm"]
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        cols.append(
            ((_residuals(names, tp, geometry, L, R, t) - _residuals(names, tm, geometry, L, R, t)) / (2 * h)).ravel()
        )
    return np.stack(cols, axis=1)


@dataclass(frozen=True)
class FixedAttachmentFit:
    """One fixed-attachment model fitted to one dataset.

    params (p,) in ``parameter_names`` order (units in the names); std_errors (p,); correlation (p, p);
    condition_number of the column-scaled J; weakest_direction (p,); residual_rms_mm (6,) per leg on the poses
    fitted; attachment: the fixed B_i, H_i (the initial geometry)."""

    model: str
    parameter_names: tuple[str, ...]
    params: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    condition_number: float
    weakest_direction: np.ndarray
    residual_rms_mm: np.ndarray
    converged: bool
    iterations: int
    n_poses: int
    elapsed_ms: float
    attachment: Geometry

    def value(self, name: str, default: float = 0.0) -> float:
        return float(self.params[self.parameter_names.index(name)]) if name in self.parameter_names else default

    def std_error(self, name: str) -> float:
        return float(self.std_errors[self.parameter_names.index(name)])

    @property
    def registration_mm_deg(self) -> tuple[np.ndarray, np.ndarray]:
        """(e_t mm (3), e ZYX deg (3)): the registration error E (zeros without the term)."""
        e_t, e_deg, _, _, _ = _unpack(self.parameter_names, self.params)
        return e_t, e_deg

    @property
    def tcp_offset_mm(self) -> np.ndarray:
        return _unpack(self.parameter_names, self.params)[2]

    @property
    def dl_mm(self) -> np.ndarray:
        return _unpack(self.parameter_names, self.params)[3]

    @property
    def length_scale(self) -> np.ndarray:
        return _unpack(self.parameter_names, self.params)[4]

    @property
    def geometry(self) -> Geometry:
        """The geometry the core gets: E and d folded into the attachment points (module docstring)."""
        e_t, e_deg, d, dl, k = _unpack(self.parameter_names, self.params)
        RE = matrix_from_euler_zyx(np.radians(e_deg))
        base = (self.attachment.base_mm - d) @ RE.T + e_t
        helmet = self.attachment.helmet_mm - d
        scale = k if "scale" in (model_terms(self.model) or ()) else None
        return Geometry(base, helmet, dl, name=f"calibration-{self.model}", length_scale=scale)

    def residuals_mm(self, lengths_raw_mm: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(6, n) f_ij on other data (e.g. held out)."""
        X = np.asarray(poses, dtype=float)
        R = matrix_from_euler_zyx(X[:, 3:6])
        return _residuals(
            self.parameter_names, self.params, self.attachment, np.asarray(lengths_raw_mm, dtype=float), R, X[:, 0:3]
        )

    def to_dict(self) -> dict:
        names = self.parameter_names
        e_t, e_deg = self.registration_mm_deg
        return {
            "model": self.model,
            "attachment_points": "fixed at the initial geometry's (" + self.attachment.name + ")",
            "parameter_names": list(names),
            "params": self.params.tolist(),
            "std_errors": self.std_errors.tolist(),
            "correlation": self.correlation.tolist(),
            "condition_number": self.condition_number,
            "weakest_direction": dict(zip(names, self.weakest_direction.tolist(), strict=True)),
            "residual_rms_mm": self.residual_rms_mm.tolist(),
            "converged": self.converged,
            "iterations": self.iterations,
            "n_poses": self.n_poses,
            "registration_error": {"translation_mm": e_t.tolist(), "euler_zyx_deg": e_deg.tolist()},
            "tcp_offset_mm": self.tcp_offset_mm.tolist(),
            "dL_mm": self.dl_mm.tolist(),
            "length_scale": self.length_scale.tolist(),
            "folded_into_geometry": "B' = E (B - d), H' = H - d: the core reports poses in the robot's frame",
        }


def fit_fixed_attachment_model(
    model: str,
    lengths_raw_mm: np.ndarray,
    poses: np.ndarray,
    initial: Geometry,
    options: GaussNewtonOptions | None = None,
) -> FixedAttachmentFit:
    """Gauss-Newton for one fixed-attachment model, B_i and H_i held at ``initial``'s, from E = I, d = 0, dL = 0,
    k = 1. Raises CalibrationInputError for bad input (as gauss_newton.calibrate), and, naming the weakest
    parameter combination, when the column-scaled Jacobian's condition number exceeds ``options.max_condition``."""
    names = parameter_names(model)
    opts = options or GaussNewtonOptions()
    t0 = time.perf_counter()
    L, X = _checked_arrays(lengths_raw_mm, poses, opts)
    R, t, _, _ = _checked_spreads(X, opts)
    n, p = L.shape[0], len(names)
    theta = np.array([1.0 if nm.startswith("k") else 0.0 for nm in names])
    f = _residuals(names, theta, initial, L, R, t)
    cost = float(np.sum(f**2))
    if np.sqrt(cost / f.size) > opts.max_initial_residual_mm:
        raise CalibrationInputError(
            f"at the initial geometry the legs miss the poses by {np.sqrt(cost / f.size):.3g} mm RMS (limit "
            f"{opts.max_initial_residual_mm} mm): check units (mm, rad), the homing offsets and the leg order"
        )
    theta, f, iterations, converged = _gauss_newton(names, theta, f, cost, initial, L, R, t, opts)
    J = _jacobian(names, theta, initial, L, R, t)
    s = np.linalg.norm(J, axis=0)
    s = np.where(s > 0, s, 1.0)
    _, sv, vt = np.linalg.svd(J / s, full_matrices=False)
    cond = float(sv[0] / max(sv[-1], 1e-300))
    w = vt[-1] / s
    w = w / np.linalg.norm(w)
    weak = w * (1.0 if w[np.argmax(np.abs(w))] > 0 else -1.0)
    _check_determined(model, names, cond, weak, opts)
    cov = _clustered_covariance(J, f, s, sv, vt, n, p)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    dd = np.where(se > 0, se, 1.0)
    return FixedAttachmentFit(
        model=model,
        parameter_names=names,
        params=theta,
        std_errors=se,
        correlation=cov / np.outer(dd, dd),
        condition_number=cond,
        weakest_direction=weak,
        residual_rms_mm=np.sqrt(np.mean(f**2, axis=1)),
        converged=converged,
        iterations=iterations,
        n_poses=n,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
        attachment=initial,
    )


def _gauss_newton(names, theta, f, cost: float, initial: Geometry, L, R, t, opts: GaussNewtonOptions):
    """Joint Gauss-Newton steps (column-scaled least squares) until the paper's stopping rule or the iteration
    limit -> (theta, residuals, iterations, converged)."""
    floor = f.size * opts.residual_floor_mm**2
    converged, iterations = False, 0
    while iterations < opts.max_iterations:
        J = _jacobian(names, theta, initial, L, R, t)
        s = np.linalg.norm(J, axis=0)
        s = np.where(s > 0, s, 1.0)
        step, *_ = np.linalg.lstsq(J / s, -f.ravel(), rcond=None)
        theta = theta + step / s
        iterations += 1
        f = _residuals(names, theta, initial, L, R, t)
        cost_new = float(np.sum(f**2))
        if not np.isfinite(cost_new):
            break
        done = cost_new <= floor or abs(cost_new - cost) <= opts.rel_cost_tol * cost
        cost = cost_new
        if done:
            converged = True
            break
    return theta, f, iterations, converged


def _check_determined(model: str, names, cond: float, weak: np.ndarray, opts: GaussNewtonOptions) -> None:
    """CalibrationInputError naming the weakest parameter combination when the condition number exceeds
    ``opts.max_condition``."""
    if cond > opts.max_condition:
        top = np.argsort(-np.abs(weak))[:3]
        combo = " + ".join(f"{weak[j]:+.2f} {names[j]}" for j in top)
        raise CalibrationInputError(
            f"model {model!r}: its parameters are not determined by these poses (condition number {cond:.3g} > "
            f"{opts.max_condition:.3g}); the weak direction is {combo}: the TCP offset needs rotations about all "
            "three axes, the registration and the scales translations across the whole workspace; or use a "
            "smaller model"
        )


def _clustered_covariance(J, f, s, sv, vt, n: int, p: int) -> np.ndarray:
    """The pose-clustered (sandwich) covariance: a pose's six residuals share its robot error (module docstring)."""
    a_inv = ((vt.T / sv**2) @ vt) / np.outer(s, s)  # (J^T J)^-1
    g = np.einsum("inp,in->np", J.reshape(N_LEGS, n, p), f)  # (n, p) J_j^T f_j per pose
    meat = g.T @ g * (n / max(n - p, 1))
    return a_inv @ meat @ a_inv
