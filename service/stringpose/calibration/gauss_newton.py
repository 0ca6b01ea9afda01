"""Per-leg kinematic calibration by Gauss-Newton, as the paper describes it, with uncertainty.

Model (paper, "Parameter optimization"): for leg i with parameters theta_i = [B_i (3), H_i (3), dL_i]
(mm; B in the ring frame, H in the helmet frame) and ground-truth poses X_j = (R_j, t_j) (helmet in ring),

    f_ij(theta_i) = L_ij + dL_i - ||R_j H_i + t_j - B_i||          (L_ij the raw encoder reading, mm)

    J_f (n x 7), row j = [ P_j^T / ||P_j||,  -P_j^T R_j / ||P_j||,  1 ],   P_j = R_j H_i + t_j - B_i

Each leg is solved on its own (its lengths depend only on its own 7 parameters and the pose): the update
d_theta solves the normal equations J^T J d_theta = -J^T f; the iteration starts at the designed
geometry with dL = 0 and stops when the cost C = sum_j f_ij^2 changes by less than 0.01 % between two
iterations (the paper's rule). Two additions, both reported: an iteration cap (``max_iterations``), and a
residual floor (``residual_floor_mm``): on exact synthetic data the cost falls to rounding level, where
its relative change is noise and the paper's rule alone would never fire.

The six legs are iterated together in one vectorized (6, n, 7) computation; a leg's parameters stop
changing once that leg has met its stopping rule, so the result is exactly that of six separate solves. A geometry
of 7 or 8 strings (docs/redundant-strings.md) is calibrated the same way, each string on its own: (N, n, 7).

Uncertainty, per leg: sigma^2 = C / (n - 7) and Cov(theta_i) = sigma^2 (J^T J)^-1 at the solution;
the standard errors are the square roots of its diagonal. They assume independent length errors of
equal variance and exact poses; ground-truth pose error (the robot's ~0.1 mm) enters the residuals and
so sigma, but is shared between legs and not modelled as such.

Identifiability. There is no exact gauge freedom in one leg's 7 parameters as long as the poses vary in
both translation and rotation: if every pose had the same rotation R, shifting B_i by R d and H_i by d
(any d) would leave every length unchanged (3 unidentifiable directions), and with rotations about a
single axis the shift along that axis stays free. The plan's +-3 deg rotations only break this weakly:
the length change of that shift is -u^T (R_j - I) d, a few hundredths of |d|. The fit is therefore
solvable but ill-conditioned along "B and H moved together": each leg report gives the condition
number of J, its singular values and the weakest direction (right singular vector of the smallest
singular value), and the standard errors show directly how poorly B_i and H_i are pinned down there.
Inputs that make the problem degenerate are refused (CalibrationInputError) before solving.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.rotations import matrix_from_euler_zyx

N_PARAMS = 7
PARAM_NAMES = ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL")


class CalibrationInputError(ValueError):
    """A calibration dataset that cannot give a meaningful fit; the message says why and what to do."""


@dataclass(frozen=True)
class GaussNewtonOptions:
    """Stopping rule and input checks.

    rel_cost_tol: stop when |C_s - C_{s-1}| <= rel_cost_tol * C_{s-1} (paper: 0.01 % = 1e-4)
    max_iterations: cap on Gauss-Newton iterations per leg (not converged when reached)
    residual_floor_mm: also stop when the RMS residual is below this (exact data)
    min_poses: fewest poses accepted (7 parameters per leg; 3 poses per parameter by default)
    min_rotation_spread_deg: smallest accepted rotation diversity (see rotation_spread_deg)
    min_translation_spread_mm: smallest accepted spread of positions along the weakest axis (RMS)
    max_condition: largest accepted condition number of a leg's Jacobian at the initial geometry
    max_initial_residual_mm: largest accepted RMS residual at the initial geometry (catches unit
        mix-ups, wrong homing, swapped legs)
    """

    rel_cost_tol: float = 1e-4
    max_iterations: int = 50
    residual_floor_mm: float = 1e-9
    min_poses: int = 21
    min_rotation_spread_deg: float = 0.5
    min_translation_spread_mm: float = 1.0
    max_condition: float = 1e7
    max_initial_residual_mm: float = 50.0


@dataclass(frozen=True)
class LegReport:
    """One leg's fit.

    leg: 1-based leg number; params (7,) [Bx, By, Bz, Hx, Hy, Hz, dL] mm; std_errors (7,) mm;
    initial_params (7,); converged: the stopping rule fired (not the cap) and the cost did not grow;
    iterations: Gauss-Newton updates applied; cost_history: C after each update (index 0 = start);
    residual_rms_mm / residual_max_mm: of f at the solution; sigma_mm: sqrt(C / (n - 7));
    condition_number: of J (n x 7) at the solution; singular_values (7,); weakest_direction (7,): the
    right singular vector of the smallest singular value; correlation (7, 7).
    """

    leg: int
    params: np.ndarray
    std_errors: np.ndarray
    initial_params: np.ndarray
    converged: bool
    iterations: int
    stop_reason: str
    cost_history: tuple[float, ...]
    residual_rms_mm: float
    residual_max_mm: float
    sigma_mm: float
    condition_number: float
    singular_values: np.ndarray
    weakest_direction: np.ndarray
    correlation: np.ndarray

    def to_dict(self) -> dict:
        p, se = self.params, self.std_errors
        return {
            "leg": self.leg,
            "B_mm": p[0:3].tolist(),
            "H_mm": p[3:6].tolist(),
            "dL_mm": float(p[6]),
            "std_errors": {"B_mm": se[0:3].tolist(), "H_mm": se[3:6].tolist(), "dL_mm": float(se[6])},
            "converged": self.converged,
            "iterations": self.iterations,
            "stop_reason": self.stop_reason,
            "cost_history_mm2": list(self.cost_history),
            "residual_rms_mm": self.residual_rms_mm,
            "residual_max_mm": self.residual_max_mm,
            "sigma_mm": self.sigma_mm,
            "condition_number": self.condition_number,
            "singular_values": self.singular_values.tolist(),
            "weakest_direction": dict(zip(PARAM_NAMES, self.weakest_direction.tolist(), strict=True)),
        }


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of ``calibrate``: the calibrated geometry and one LegReport per leg."""

    geometry: Geometry
    initial_geometry: Geometry
    legs: tuple[LegReport, ...]
    n_poses: int
    elapsed_ms: float
    rotation_spread_deg: float
    translation_spread_mm: float
    options: GaussNewtonOptions = field(default_factory=GaussNewtonOptions)

    @property
    def converged(self) -> bool:
        return all(leg.converged for leg in self.legs)

    @property
    def std_errors(self) -> np.ndarray:
        """(6, 7) standard errors, rows like Geometry.params."""
        return np.stack([leg.std_errors for leg in self.legs])

    @property
    def params(self) -> np.ndarray:
        return self.geometry.params

    def to_dict(self) -> dict:
        return {
            "geometry": self.geometry.to_dict(),
            "initial_geometry": self.initial_geometry.to_dict(),
            "converged": self.converged,
            "n_poses": self.n_poses,
            "elapsed_ms": self.elapsed_ms,
            "rotation_spread_deg": self.rotation_spread_deg,
            "translation_spread_mm": self.translation_spread_mm,
            "legs": [leg.to_dict() for leg in self.legs],
            "method": "per-leg Gauss-Newton (normal equations), stop at 0.01 % cost change",
        }


# ---------------------------------------------------------------- model pieces (pure)
def leg_residuals_from_params(
    params: np.ndarray, lengths_raw_mm: np.ndarray, rotations: np.ndarray, translations_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals and leg vectors for all legs at once.

    params (6, 7); lengths_raw_mm (n, 6); rotations (n, 3, 3) R_j; translations_mm (n, 3) t_j
    -> f (6, n) mm = L_ij + dL_i - ||P_ij||, P (6, n, 3) mm = R_j H_i + t_j - B_i (ring frame).
    """
    B, H, dL = params[:, 0:3], params[:, 3:6], params[:, 6]
    RH = np.einsum("jab,ib->ija", rotations, H)  # (6, n, 3)
    P = RH + translations_mm[None, :, :] - B[:, None, :]
    f = lengths_raw_mm.T + dL[:, None] - np.linalg.norm(P, axis=-1)
    return f, P


def leg_jacobians_from_params(params: np.ndarray, rotations: np.ndarray, translations_mm: np.ndarray) -> np.ndarray:
    """(6, 7) params, (n, 3, 3) R_j, (n, 3) t_j -> (6, n, 7) J_f per leg (the paper's eq. for J_f)."""
    _, P = leg_residuals_from_params(
        params, np.zeros((rotations.shape[0], params.shape[0])), rotations, translations_mm
    )
    return _jacobians(P, rotations)


def _jacobians(P: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    n = P.shape[1]
    U = P / np.linalg.norm(P, axis=-1, keepdims=True)
    J = np.empty((P.shape[0], n, N_PARAMS))
    J[..., 0:3] = U
    J[..., 3:6] = -np.einsum("ija,jab->ijb", U, rotations)
    J[..., 6] = 1.0
    return J


def rotation_spread_deg(rotations: np.ndarray) -> float:
    """(n, 3, 3) rotations -> how well they separate B from H (deg).

    sqrt of the smallest eigenvalue of (1/n) sum_j (R_j - Rbar)^T (R_j - Rbar), Rbar the chordal mean:
    about the RMS rotation, about the worst axis, away from a common orientation. 0 when all rotations
    are equal or all share one axis (then B and H cannot be told apart along it).
    """
    M = rotations.mean(axis=0)
    u, _, vt = np.linalg.svd(M)
    Rbar = u @ vt
    D = rotations - Rbar
    S = np.einsum("jab,jac->bc", D, D) / rotations.shape[0]
    lam = max(float(np.linalg.eigvalsh(S)[0]), 0.0)
    return math.degrees(math.sqrt(lam))


def translation_spread_mm(translations_mm: np.ndarray) -> float:
    """(n, 3) positions -> RMS spread along the least-covered axis (mm): sqrt of the smallest covariance eigenvalue."""
    c = np.cov(translations_mm.T, bias=True) if translations_mm.shape[0] > 1 else np.zeros((3, 3))
    return math.sqrt(max(float(np.linalg.eigvalsh(np.atleast_2d(c))[0]), 0.0))


# ---------------------------------------------------------------- input checks (at the edge)
def _checked_inputs(lengths_raw_mm, poses, initial: Geometry, opts: GaussNewtonOptions):
    if not isinstance(initial, Geometry):
        raise CalibrationInputError(
            f"initial geometry must be a stringpose Geometry, got {type(initial).__name__}; "
            "load one with stringpose.config.load_geometry or designed_geometry()"
        )
    L, X = _checked_arrays(lengths_raw_mm, poses, opts, initial.n_legs)
    R, t, rs, ts = _checked_spreads(X, opts)
    return L, X, R, t, rs, ts


def _checked_arrays(
    lengths_raw_mm, poses, opts: GaussNewtonOptions, n_legs: int = N_LEGS
) -> tuple[np.ndarray, np.ndarray]:
    """The inputs as float arrays L (n, legs), X (n, 6), or CalibrationInputError (shape, count, finite, radians).
    ``n_legs``: the strings of the initial geometry (6; 7 or 8 with redundant strings, each calibrated on its own)."""
    try:
        L = np.asarray(lengths_raw_mm, dtype=float)
        X = np.asarray(poses, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationInputError(f"lengths and poses must be numeric arrays: {exc}") from None
    if L.ndim != 2 or L.shape[1] != n_legs:
        raise CalibrationInputError(
            f"lengths_raw_mm must have shape (n, {n_legs}) (one raw encoder reading per leg per pose, mm), "
            f"got {L.shape}"
        )
    if X.ndim != 2 or X.shape[1] != 6:
        raise CalibrationInputError(
            f"poses must have shape (n, 6) [t_mm(3), euler_zyx_rad(3)] (helmet in ring), got {X.shape}"
        )
    if L.shape[0] != X.shape[0]:
        raise CalibrationInputError(
            f"lengths_raw_mm has {L.shape[0]} rows but poses has {X.shape[0]}: each pose needs exactly one "
            "row of six readings taken at it; drop the unmatched samples"
        )
    n = L.shape[0]
    if n < opts.min_poses:
        raise CalibrationInputError(
            f"only {n} poses: each leg has {N_PARAMS} parameters and the fit needs at least {opts.min_poses} "
            "poses to estimate them and their uncertainty; collect the calibration plan "
            "(stringpose.calibration.plans.calibration_plan: 738 poses)"
        )
    for name, a in (("lengths_raw_mm", L), ("poses", X)):
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            r, c = bad[0]
            raise CalibrationInputError(
                f"{name}[{r}, {c}] is {a[r, c]} ({len(bad)} non-finite value(s) in all, first in row {r}); "
                "drop those samples (a missed reading or a failed robot query) and calibrate again"
            )
    ang = np.abs(X[:, 3:6]).max()
    if ang > math.pi / 2:
        raise CalibrationInputError(
            f"a pose has an Euler angle of {ang:.3g}: poses must be in radians and within +-90 deg "
            "(the calibration plan stays within about +-10 deg); convert degrees with numpy.radians"
        )
    return L, X


def _checked_spreads(X: np.ndarray, opts: GaussNewtonOptions):
    """Poses (n, 6) -> R (n, 3, 3), t (n, 3), rotation spread (deg), translation spread (mm); refuses too little."""
    R = matrix_from_euler_zyx(X[:, 3:6])
    t = X[:, 0:3]
    rs = rotation_spread_deg(R)
    ts = translation_spread_mm(t)
    if ts < opts.min_translation_spread_mm:
        raise CalibrationInputError(
            f"the poses' positions spread only {ts:.3g} mm (RMS) along their least-covered axis "
            f"(need >= {opts.min_translation_spread_mm} mm): dL_i and the attachment points cannot be told "
            "apart; move the helmet through the whole 15 mm calibration lattice in all three axes"
        )
    if rs < opts.min_rotation_spread_deg:
        raise CalibrationInputError(
            f"the poses' rotations differ by only {rs:.3g} deg (RMS about the least-covered axis; need >= "
            f"{opts.min_rotation_spread_deg} deg): with (nearly) one orientation, moving B_i and H_i together "
            "changes no length, so they cannot be separated; add passes with rotations about all three axes "
            "(the plan: five passes with Euler angles ~ N(0, 3 deg))"
        )
    return R, t, rs, ts


# ---------------------------------------------------------------- the solver
def calibrate(
    lengths_raw_mm: np.ndarray,
    poses: np.ndarray,
    initial: Geometry,
    options: GaussNewtonOptions | None = None,
    name: str | None = None,
) -> CalibrationResult:
    """Per-leg Gauss-Newton calibration.

    lengths_raw_mm: (n, 6) raw encoder readings (homed, mm; geometric length = raw + dL)
    poses: (n, 6) ground-truth poses [t_mm, euler_zyx_rad], helmet in ring (e.g. robot-reported)
    initial: the starting geometry (the designed one); its dL is ignored and the fit starts at dL = 0
    -> CalibrationResult. Raises CalibrationInputError for degenerate data (nothing else on bad input).
    A leg that hits the iteration cap is reported with converged=False; check ``result.converged``
    before using the geometry.
    """
    opts = options or GaussNewtonOptions()
    t0 = time.perf_counter()
    L, X, R, t, rs, ts = _checked_inputs(lengths_raw_mm, poses, initial, opts)
    n = L.shape[0]

    theta0 = initial.params.copy()
    theta0[:, 6] = 0.0
    f, P, cost, J = _checked_start(theta0, L, R, t, opts, rs, ts)
    it = _iterate(theta0.copy(), f, P, cost, J, L, R, t, opts)
    legs = _leg_reports(it, theta0, n)
    geometry = Geometry.from_params(it.theta, name=name or "calibration")
    if name is None:
        geometry = geometry.with_name(f"calibration-{geometry.digest()[:8]}")
    return CalibrationResult(
        geometry=geometry,
        initial_geometry=initial,
        legs=tuple(legs),
        n_poses=n,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
        rotation_spread_deg=rs,
        translation_spread_mm=ts,
        options=opts,
    )


def _checked_start(theta0, L, R, t, opts: GaussNewtonOptions, rs: float, ts: float):
    """Residuals f, leg vectors P, costs and Jacobians at the initial parameters; refuses a start that is
    far off (units, homing, leg order) or ill-conditioned (poses that do not excite all 7 parameters)."""
    n = L.shape[0]
    f, P = leg_residuals_from_params(theta0, L, R, t)
    cost = np.einsum("ij,ij->i", f, f)
    rms0 = np.sqrt(cost / n)
    worst = int(np.argmax(rms0))
    if rms0[worst] > opts.max_initial_residual_mm:
        raise CalibrationInputError(
            f"at the initial geometry leg {worst + 1}'s lengths miss the poses by {rms0[worst]:.3g} mm RMS "
            f"(limit {opts.max_initial_residual_mm} mm): check units (mm, rad), the homing offsets, the leg "
            "order of the readings and that poses are helmet-in-ring"
        )
    J = _jacobians(P, R)
    sv0 = np.linalg.svd(J, compute_uv=False)
    cond0 = sv0[:, 0] / np.maximum(sv0[:, -1], 1e-300)
    worst = int(np.argmax(cond0))
    if cond0[worst] > opts.max_condition:
        raise CalibrationInputError(
            f"leg {worst + 1}'s Jacobian at the initial geometry has condition number {cond0[worst]:.3g} "
            f"(limit {opts.max_condition:.3g}): the poses do not excite all 7 parameters (position spread "
            f"{ts:.3g} mm, rotation spread {rs:.3g} deg); use poses spread through the workspace in translation "
            "and rotation (the calibration plan)"
        )
    return f, P, cost, J


@dataclass
class _Iteration:
    """State of the six legs' Gauss-Newton iteration (at its end: the solution)."""

    theta: np.ndarray
    f: np.ndarray
    cost: np.ndarray
    J: np.ndarray
    history: list[list[float]]
    iterations: np.ndarray
    reason: list[str]


def _iterate(theta, f, P, cost, J, L, R, t, opts: GaussNewtonOptions) -> _Iteration:
    """Gauss-Newton updates of all legs together until each leg has met its stopping rule."""
    n = L.shape[0]
    history = [[float(c)] for c in cost]
    n_legs = theta.shape[0]
    active = np.ones(n_legs, dtype=bool)
    iterations = np.zeros(n_legs, dtype=int)
    reason = ["max_iterations"] * n_legs
    floor_cost = n * opts.residual_floor_mm**2
    for i in range(n_legs):
        if cost[i] <= floor_cost:
            active[i] = False
            reason[i] = "residual_floor"
    while active.any():
        JtJ = np.einsum("inp,inq->ipq", J, J)
        Jtf = np.einsum("inp,in->ip", J, f)
        try:
            dtheta = -np.linalg.solve(JtJ, Jtf[..., None])[..., 0]
        except np.linalg.LinAlgError:
            for i in np.flatnonzero(active):
                reason[i] = "singular_normal_equations"
            active[:] = False
            break
        dtheta[~active] = 0.0
        theta = theta + dtheta
        f_new, P_new = leg_residuals_from_params(theta, L, R, t)
        cost_new = np.einsum("ij,ij->i", f_new, f_new)
        for i in np.flatnonzero(active):
            iterations[i] += 1
            history[i].append(float(cost_new[i]))
            _apply_stopping_rule(i, cost_new[i], cost[i], iterations[i], floor_cost, opts, active, reason)
        f, P, cost = f_new, P_new, cost_new
        J = _jacobians(P, R)
    return _Iteration(theta, f, cost, J, history, iterations, reason)


def _apply_stopping_rule(i, cost_new, cost_old, iterations, floor_cost, opts, active, reason) -> None:
    """Leg i after an update: deactivate it (and record why) if a stopping rule fires."""
    if cost_new <= floor_cost:
        active[i] = False
        reason[i] = "residual_floor"
    elif abs(cost_new - cost_old) <= opts.rel_cost_tol * cost_old:
        active[i] = False
        reason[i] = "cost_change"
    elif iterations >= opts.max_iterations or not np.isfinite(cost_new):
        active[i] = False
        reason[i] = "max_iterations" if np.isfinite(cost_new) else "non_finite"


def _leg_reports(it: _Iteration, theta0: np.ndarray, n: int) -> list[LegReport]:
    """Uncertainty and diagnostics at the solution, one LegReport per leg."""
    _, sv, vt = np.linalg.svd(it.J, full_matrices=False)
    dof = n - N_PARAMS
    sigma2 = it.cost / dof
    legs = []
    for i in range(it.theta.shape[0]):
        # (J^T J)^-1 through the SVD: V diag(1/s^2) V^T (better conditioned than inverting J^T J)
        cov = sigma2[i] * (vt[i].T / sv[i] ** 2) @ vt[i]
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        d = np.where(se > 0, se, 1.0)
        corr = cov / np.outer(d, d)
        grew = it.history[i][-1] > it.history[i][0]
        legs.append(
            LegReport(
                leg=i + 1,
                params=it.theta[i].copy(),
                std_errors=se,
                initial_params=theta0[i].copy(),
                converged=it.reason[i] in ("cost_change", "residual_floor") and not grew,
                iterations=int(it.iterations[i]),
                stop_reason=it.reason[i],
                cost_history=tuple(it.history[i]),
                residual_rms_mm=float(math.sqrt(it.cost[i] / n)),
                residual_max_mm=float(np.abs(it.f[i]).max()),
                sigma_mm=float(math.sqrt(sigma2[i])),
                condition_number=float(sv[i, 0] / max(sv[i, -1], 1e-300)),
                singular_values=sv[i].copy(),
                weakest_direction=vt[i, -1] * (1.0 if vt[i, -1][np.argmax(np.abs(vt[i, -1]))] > 0 else -1.0),
                correlation=corr,
            )
        )
    return legs


# ---------------------------------------------------------------- held-out validation
@dataclass(frozen=True)
class ValidationReport:
    """How a geometry explains held-out data.

    residual_rms_mm (6,): per-leg RMS of L + dL - ||X H - B|| (joint space)
    fk_converged: how many of the n samples FK solved; translation_rms_mm / rotation_rms_deg: RMS of the
    full pose errors ||t_e - t_r|| and angle(R_e^T R_r) over the converged samples (task space)
    """

    n: int
    residual_rms_mm: np.ndarray
    fk_converged: int
    translation_rms_mm: float
    rotation_rms_deg: float

    def to_dict(self) -> dict:
        return {
            "n": self.n,
            "residual_rms_mm": self.residual_rms_mm.tolist(),
            "fk_converged": self.fk_converged,
            "translation_rms_mm": self.translation_rms_mm,
            "rotation_rms_deg": self.rotation_rms_deg,
        }


def validate(
    geometry: Geometry, lengths_raw_mm: np.ndarray, poses: np.ndarray, seed_pose: np.ndarray | None = None
) -> ValidationReport:
    """Score a geometry on held-out (n, strings) raw lengths and (n, 6) ground-truth poses -> ValidationReport.

    FK is seeded with ``seed_pose`` (nominal by default) for every sample, as at a cold start.
    Raises CalibrationInputError on mismatched shapes or non-finite values (min_poses does not apply).
    """
    from ..kinematics.fk import poses_from_lengths
    from ..kinematics.rotations import angle_from_matrix

    L, X, R, t, _, _ = _checked_inputs(
        lengths_raw_mm,
        poses,
        geometry,
        GaussNewtonOptions(min_poses=1, min_rotation_spread_deg=0.0, min_translation_spread_mm=0.0),
    )
    scaled = L * geometry.length_scale if geometry.has_length_scale else L
    f, P = leg_residuals_from_params(geometry.params, scaled, R, t)
    if geometry.has_guide:  # the wrap round each exit guide, r_i phi_ij (kinematics/geometry.py)
        assert geometry.guide_radius_mm is not None
        cos_phi = np.einsum("ija,ia->ij", P, geometry.guide_axis) / np.linalg.norm(P, axis=-1)
        f = f - geometry.guide_radius_mm[:, None] * np.arccos(np.clip(cos_phi, -1.0, 1.0))
    if geometry.redundant:  # 7 or 8 strings: least squares over all of them (kinematics/redundant.py)
        from ..kinematics.redundant import poses_from_lengths_n

        fk = poses_from_lengths_n(geometry.lengths_from_raw_mm(L), geometry, seed=seed_pose, chain=False)
    else:
        fk = poses_from_lengths(geometry.lengths_from_raw_mm(L), geometry, seed=seed_pose, chain=False)
    ok = fk.converged
    if ok.any():
        te = np.linalg.norm(fk.poses[ok, 0:3] - t[ok], axis=1)
        Re = matrix_from_euler_zyx(fk.poses[ok, 3:6])
        ang = angle_from_matrix(np.einsum("jba,jbc->jac", Re, R[ok]))
        t_rms = float(np.sqrt(np.mean(te**2)))
        r_rms = math.degrees(float(np.sqrt(np.mean(ang**2))))
    else:
        t_rms = r_rms = math.nan
    return ValidationReport(
        n=L.shape[0],
        residual_rms_mm=np.sqrt(np.mean(f**2, axis=1)),
        fk_converged=int(ok.sum()),
        translation_rms_mm=t_rms,
        rotation_rms_deg=r_rms,
    )


def holdout_split(n: int, holdout_fraction: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Indices (fit, held_out) of a seeded random split of n samples."""
    if not 0.0 < holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
    idx = np.random.default_rng(seed).permutation(n)
    k = max(1, int(round(n * holdout_fraction)))
    return np.sort(idx[k:]), np.sort(idx[:k])
